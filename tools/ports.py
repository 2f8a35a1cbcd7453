"""A free TCP port on loopback, for the tests and benchmarks that start Zenoh routers, peers
and Dask schedulers (the OS picks it; nothing listens on it when this returns, so a
process started right after can bind it)."""
from __future__ import annotations

import socket

__all__ = ["free_tcp_port"]


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]
