"""Network helpers for the tests and benchmarks: a free TCP port on loopback, for those that
start Zenoh routers, peers and Dask schedulers (the OS picks it; nothing listens on it when
this returns, so a process started right after can bind it), and whether this process may
make a private network namespace (``unshare -n``), for those that run udp_multicast CAN or
a fleet of processes where no frame can leave the machine."""
from __future__ import annotations

import shutil
import socket
import subprocess

__all__ = ["free_tcp_port", "can_unshare_net"]


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def can_unshare_net() -> bool:
    """``unshare -n`` is permitted here (root or user namespaces) and ``ip`` exists to bring
    the namespace's loopback up."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    return subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode == 0
