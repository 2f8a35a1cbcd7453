"""python-can buses from config, and a link that never blocks the loop.

``make_bus`` builds ``socketcan`` (``can0``, ``vcan0``: kernel ID filters, enlarged
receive buffer), python-can ``virtual`` (one process) or ``udp_multicast`` (across
processes; only ever inside a private network namespace, see ENVIRONMENT.md).

:class:`BusLink` wraps one bus for the fixed-rate loop and handles the traps that
python-can and SocketCAN set (issue 5):

- SocketCAN receive timestamps are wall-clock (``CLOCK_REALTIME``): converted once
  here to the monotonic clock the loop runs on; a timestamp that is in the future
  or older than a second (a wall-clock step) is replaced by the receive time and
  counted.
- ``BusState`` reads ``ACTIVE`` on socketcan whatever the controller state: bus-off
  and error-passive show only as error frames (which bypass the ID filters, and
  python-can receives them by default); they are counted here, bus-off separately.
- ``send()`` raises ``CanOperationError`` on ENOBUFS ("No buffer space available")
  even with a timeout (default ``txqueuelen`` is 10): sends use ``timeout=0``, are
  retried a bounded number of times within the tick, then dropped and counted.
- An interface that goes down (ENETDOWN, ENODEV, a closed socket) marks the link
  down; it is reopened with exponential backoff, each attempt and success counted.
  Neither the old bus's ``shutdown()`` nor ``make_bus()`` runs in a tick (both can block
  on a socket or a driver): each runs on a short-lived helper thread, and the tick only
  looks whether an attempt has finished (``service``).
- A full socket receive buffer drops frames silently: ``recv`` never says so.  The
  kernel counts them (``sk_drops``, what candump prints as DROPCOUNT); ``socket_drops``
  reads that count (``SO_MEMINFO``) and the link reports it, summed over reconnects,
  as ``rx_kernel_dropped``.
- The ``virtual`` bus deep-copies every frame into every other receiver's unbounded
  queue: a sender that outruns its receiver grows memory instead of dropping.  The
  loop drains every tick, so this only matters for senders (the replay tool paces).
"""
from __future__ import annotations

import errno
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

import can

from ..config import INTERFACES, BusConfig

__all__ = ["BusConfig", "BusLink", "BusStats", "make_bus", "set_rcvbuf", "socket_drops", "INTERFACES"]

CAN_ERR_BUSOFF = 0x040          # linux/can/error.h: error class in the error frame's ID
_CAN_EFF_FLAG, _CAN_RTR_FLAG, _CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000   # linux/can.h
_DOWN_ERRNOS = {errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF, errno.ENETUNREACH}
_SO_MEMINFO, _SK_MEMINFO_DROPS, _SK_MEMINFO_VARS = 55, 8, 9     # asm-generic/socket.h, linux/sock_diag.h
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


def socket_drops(sock) -> int | None:
    """Frames the kernel dropped on ``sock`` because its receive buffer was full (``sk_drops``:
    candump's DROPCOUNT), or None where the kernel does not say (not Linux, before 4.12)."""
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, 4 * _SK_MEMINFO_VARS)
    except (OSError, AttributeError, TypeError):
        return None
    i = 4 * _SK_MEMINFO_DROPS
    return int.from_bytes(raw[i:i + 4], sys.byteorder) if len(raw) >= i + 4 else None


def set_rcvbuf(sock, nbytes: int, force: bool = False) -> int:
    """Ask for an ``nbytes`` receive buffer; returns what the kernel granted (it doubles the
    request for its own bookkeeping and caps it at ``net.core.rmem_max``).  ``force``: as
    candump ``-r``, when the cap leaves less, ``SO_RCVBUFFORCE`` (granted with CAP_NET_ADMIN)."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
        if force and sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) < nbytes:
            sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, nbytes)
    except OSError:
        pass                               # capped or not permitted: the granted size is reported
    try:
        return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    except OSError:
        return 0


def make_bus(cfg: BusConfig, rx_ids: list[int] | None = None) -> can.BusABC:
    """Open the configured bus; ``rx_ids`` become kernel filters on socketcan."""
    cfg.validate()
    if cfg.interface == "socketcan":
        filters = None
        if cfg.kernel_filters and rx_ids:
            filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in rx_ids]
        bus = can.Bus(interface="socketcan", channel=cfg.channel, can_filters=filters,
                      receive_own_messages=False)
        sock = getattr(bus, "socket", None)
        if sock is not None and cfg.receive_buffer_bytes:
            set_rcvbuf(sock, cfg.receive_buffer_bytes)     # capped by net.core.rmem_max; the granted size is reported
        return bus
    if cfg.interface == "virtual":
        return can.Bus(interface="virtual", channel=cfg.channel, receive_own_messages=False)
    # udp_multicast: no kernel filters (python-can would filter in user space; the codec
    # counts unknown IDs instead).  "rt" picks python-can's IPv4 default group, which the
    # private-namespace recipe routes onto loopback.
    from can.interfaces.udp_multicast import UdpMulticastBus
    group = UdpMulticastBus.DEFAULT_GROUP_IPv4 if cfg.channel == "rt" else cfg.channel
    return can.Bus(interface="udp_multicast", channel=group, receive_own_messages=False)


@dataclass
class BusStats:
    rx_frames: int = 0
    rx_error_frames: int = 0
    rx_bus_off: int = 0
    rx_remote: int = 0
    rx_ts_fixed: int = 0                  # timestamps replaced by the receive time (clock step)
    tx_frames: int = 0
    tx_retries: int = 0
    tx_dropped: int = 0
    down_events: int = 0
    reconnect_attempts: int = 0
    reconnects: int = 0
    last_error: str = ""
    rcvbuf_bytes: int = 0
    rx_kernel_dropped: int = 0            # dropped by the kernel, receive buffer full (socketcan; see socket_drops)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _quiet(fn):
    def run():
        try:
            fn()
        except Exception:
            pass
    return run


class _Attempt(threading.Thread):
    """One ``make_bus`` on a helper thread; its result is read by the tick once it is done."""

    def __init__(self, fn, t_start: float) -> None:
        super().__init__(name="rt-bus-reconnect", daemon=True)
        self.fn, self.t_start = fn, t_start
        self.bus = None
        self.error: BaseException | None = None
        self.start()

    def run(self) -> None:
        try:
            self.bus = self.fn()
        except (can.CanError, OSError, ValueError) as e:
            self.error = e
        except Exception as e:            # anything else a driver raises: a failed attempt, counted
            self.error = e


@dataclass
class BusLink:
    """A bus as the loop uses it: ``recv_nowait``, ``send``, reconnect on ``service``."""

    cfg: BusConfig
    rx_ids: list[int] | None = None
    stats: BusStats = field(default_factory=BusStats)
    bus: can.BusABC | None = None

    def __post_init__(self) -> None:
        self._retry_at = 0.0
        self._attempt: _Attempt | None = None   # a reconnect in flight
        self._clock = time.monotonic            # replaceable in tests
        self._backoff = self.cfg.reconnect_min_s
        # wall -> monotonic offset, measured once (see module docstring)
        self._wall_minus_mono = time.time() - time.monotonic()
        self.last_rx_mono = 0.0
        self._drops_before = 0                  # kernel drops on the sockets closed by reconnects
        if self.bus is None:
            self.bus = make_bus(self.cfg, self.rx_ids)     # start-up: errors propagate to the user
        self._attach()

    def _attach(self) -> None:
        """Pick the receive path for the current bus (raw socket on socketcan)."""
        self._note_rcvbuf()
        self._raw = None
        bus = self.bus
        if bus is None:
            self._recv = None
            return
        if self.cfg.interface == "socketcan" and getattr(bus, "socket", None) is not None:
            bus.socket.setblocking(False)
            self._raw = bus.socket
        # python-can's virtual bus: its _recv_internal is a bare queue get; BusABC.recv adds
        # filter and timeout bookkeeping per call that the loop does not need (no filters set)
        elif self.cfg.interface == "virtual" and hasattr(bus, "_recv_internal") and not getattr(bus, "_filters", None):
            self._recv = bus._recv_internal
        else:
            self._recv = bus.recv

    def _note_rcvbuf(self) -> None:
        sock = getattr(self.bus, "socket", None)
        try:
            self.stats.rcvbuf_bytes = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) if sock else 0
        except OSError:
            self.stats.rcvbuf_bytes = 0

    @property
    def up(self) -> bool:
        return self.bus is not None

    def recv_nowait(self) -> tuple[int, bytes] | None:
        """One pending data frame as ``(can_id, data)``, or None.  Never blocks.

        ``can_id`` carries bit 31 for an extended ID (as SocketCAN's CAN_EFF_FLAG) so
        that it never matches a standard ID.  Error frames are counted and skipped,
        remote frames counted and skipped.  On socketcan the raw socket is read
        directly (non-blocking ``recv`` of one 16-byte ``struct can_frame``): python-can's
        ``recv`` costs a ``select`` and a Message object per frame, which at 5 frames per
        tick was a third of the tick.  The loop stamps frames with its tick time; the
        python-can path converts the message's wall-clock stamp to monotonic once,
        here, for ``last_rx_mono``.
        """
        sock = self._raw
        if sock is not None:
            while True:
                try:
                    fr = sock.recv(16)
                except BlockingIOError:
                    return None
                except OSError as e:
                    self._down(e)
                    return None
                cid = int.from_bytes(fr[0:4], "little")
                if cid & _CAN_ERR_FLAG:
                    self.stats.rx_error_frames += 1
                    if cid & CAN_ERR_BUSOFF:
                        self.stats.rx_bus_off += 1
                    continue
                if cid & _CAN_RTR_FLAG:
                    self.stats.rx_remote += 1
                    continue
                self.stats.rx_frames += 1
                n = fr[4]
                return (cid & 0x1FFFFFFF) | (0x80000000 if cid & _CAN_EFF_FLAG else 0), fr[8:8 + n]
        bus = self.bus
        if bus is None:
            return None
        while True:
            try:
                msg = self._recv(0.0)
            except (can.CanError, OSError, ValueError) as e:
                self._down(e)
                return None
            if isinstance(msg, tuple):           # _recv_internal returns (msg, filtered)
                msg = msg[0]
            if msg is None:
                return None
            if msg.is_error_frame:
                self.stats.rx_error_frames += 1
                if msg.arbitration_id & CAN_ERR_BUSOFF:
                    self.stats.rx_bus_off += 1
                continue
            if msg.is_remote_frame:
                self.stats.rx_remote += 1
                continue
            self.stats.rx_frames += 1
            ts = msg.timestamp - self._wall_minus_mono
            now_mono = time.monotonic()
            if not (now_mono - 1.0 <= ts <= now_mono + 0.001):
                ts = now_mono
                self.stats.rx_ts_fixed += 1
            self.last_rx_mono = ts
            return (msg.arbitration_id | (0x80000000 if msg.is_extended_id else 0)), msg.data

    def send(self, msg: can.Message) -> bool:
        """Send without blocking; bounded retry on no-buffer-space; False if dropped."""
        bus = self.bus
        if bus is None:
            self.stats.tx_dropped += 1
            return False
        for attempt in range(self.cfg.tx_retries + 1):
            try:
                bus.send(msg, timeout=0.0)
                self.stats.tx_frames += 1
                return True
            except (can.CanError, OSError) as e:
                code = getattr(e, "error_code", None) or getattr(e, "errno", None)
                if code in _DOWN_ERRNOS or "Network is down" in str(e) or "Bad file descriptor" in str(e):
                    self._down(e)
                    break
                self.stats.last_error = str(e)[:120]
                if attempt < self.cfg.tx_retries:
                    self.stats.tx_retries += 1
        self.stats.tx_dropped += 1
        return False

    def report(self) -> dict:
        """The counters, with the kernel's drops read now (any thread: one getsockopt)."""
        sock = getattr(self.bus, "socket", None)
        d = socket_drops(sock) if sock is not None else None
        self.stats.rx_kernel_dropped = self._drops_before + (d or 0)
        return self.stats.as_dict()

    def _keep_drops(self, bus) -> None:
        sock = getattr(bus, "socket", None)
        self._drops_before += (socket_drops(sock) or 0) if sock is not None else 0

    def _down(self, e: BaseException) -> None:
        self.stats.down_events += 1
        self.stats.last_error = str(e)[:120]
        old, self.bus = self.bus, None
        self._keep_drops(old)
        self._raw = None
        self._recv = None
        self._retry_at = self._clock() + self._backoff
        if old is not None:
            # off the tick: closing a broken socket can block, and may itself fail (it is gone anyway)
            threading.Thread(target=_quiet(old.shutdown), name="rt-bus-shutdown", daemon=True).start()

    def service(self, now_s: float | None = None) -> None:
        """Called once per tick: reopen a down interface when its backoff has passed.

        The backoff runs on the link's own monotonic clock, not on the controller time
        the loop passes (``now_s``, unused): that one is time-scaled in HIL runs and
        synthetic in lockstep tests, and would stretch or freeze the backoff.
        """
        if self.bus is None:
            self._service(self._clock())

    def _service(self, now_mono: float) -> None:
        att = self._attempt
        if att is not None:
            if att.is_alive():
                return                                   # still trying, on its own thread
            self._attempt = None
            if att.bus is not None:
                self.bus = att.bus
                self.stats.reconnects += 1
                self._backoff = self.cfg.reconnect_min_s
                self._attach()
                return
            self.stats.last_error = str(att.error)[:120]
            self._backoff = min(2.0 * self._backoff, self.cfg.reconnect_max_s)
            self._retry_at = att.t_start + self._backoff
        if now_mono < self._retry_at:
            return
        self.stats.reconnect_attempts += 1
        self._attempt = _Attempt(lambda: make_bus(self.cfg, self.rx_ids), now_mono)

    def settle(self, timeout_s: float = 5.0) -> None:
        """Wait for a reconnect attempt in flight (tests, and close)."""
        if self._attempt is not None:
            self._attempt.join(timeout_s)

    def close(self) -> None:
        att, self._attempt = self._attempt, None
        if att is not None:
            att.join(2.0)
            if att.bus is not None:
                _quiet(att.bus.shutdown)()
        if self.bus is not None:
            self._keep_drops(self.bus)             # the last socket's drops, before it closes
            try:
                self.bus.shutdown()
            finally:
                self.bus = None
                self._raw = None
