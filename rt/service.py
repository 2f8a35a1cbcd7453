"""Running as a systemd service: notifications, the watchdog, the journal, and ``rt service``.

Rules (each implemented below, in this order):

1. **Notify protocol** (``sd_notify(3)``) through ``cysystemd``, which wraps libsystemd's own
   ``sd_notify`` (its wheels carry libsystemd, so nothing is hand-written here).  Only
   when ``$NOTIFY_SOCKET`` is set (started by systemd with ``Type=notify``); otherwise every
   call is a no-op.  Under systemd without cysystemd, ``rt run`` refuses to start
   (systemd would otherwise kill it at ``TimeoutStartSec`` with no reason given).
2. **READY=1** once the bus is open and diagnostics have started, just before the loop's
   first tick; **STOPPING=1** when a stop is asked for; **STATUS=** a one-line summary
   every status interval.
3. **WATCHDOG=1** only while the loop's ticks are on time: a supervisor thread wakes every
   ``min(1 s, WatchdogSec / 3)`` and pings only if the loop completed at least
   :data:`ON_TIME_FRACTION` of the ticks its rate asks for since the last wake.  A loop
   stuck in a tick, stopped (``kill -STOP``) or overrunning so often that it skips most
   deadlines stops the pings, and systemd restarts the service after ``WatchdogSec``.
4. **No status work on the loop thread**: the status line, its percentiles and STATUS=
   are computed by the supervisor thread from the loop's counters (plain ints, read
   without locks; a sample may be one tick old).  The thread is started before the loop
   asks for SCHED_FIFO, so it stays a normal thread; each wake it first waits for the
   loop's idle window (``Controller.idle_window``: just after a tick, while the loop
   sleeps), so its share of the interpreter lock never lands on the loop's wake-up.
5. **Logs** go through a bounded queue to a listener thread (``logging.handlers``), so a
   slow stderr or journal never blocks the thread that logs; a full queue drops the record
   and counts it.  The handler is the journal (``cysystemd.journal``, with the structured
   fields ``RT_VEHICLE_ID``, ``RT_TICKS``, ``RT_OVERRUNS``, ``RT_STALE_MASK`` ... and the
   level as ``PRIORITY``) when stderr is the journal stream (``$JOURNAL_STREAM``, as
   systemd documents) or ``--log journal``; plain stderr otherwise.
"""
from __future__ import annotations

import argparse
import logging
import logging.handlers
import os
import queue
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

__all__ = ["Notifier", "Supervisor", "setup_logging", "ON_TIME_FRACTION", "watchdog_interval_s"]

#: the share of the expected ticks a supervision interval must see for a watchdog ping
ON_TIME_FRACTION = 0.9


# --- 1-3: the notify protocol -----------------------------------------------------------
def watchdog_interval_s(env: dict[str, str] | None = None) -> float | None:
    """systemd's WatchdogSec for this process (``$WATCHDOG_USEC``, ``$WATCHDOG_PID``), or None."""
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None                     # meant for another process of the unit
    try:
        v = int(usec)
    except ValueError:
        return None
    return v / 1e6 if v > 0 else None


class Notifier:
    """``sd_notify`` messages; a no-op outside systemd.  Counts what it sent and what failed."""

    def __init__(self) -> None:
        env = os.environ                  # libsystemd reads $NOTIFY_SOCKET itself
        self.enabled = bool(env.get("NOTIFY_SOCKET"))
        self.watchdog_s = watchdog_interval_s(env) if self.enabled else None
        self.sent: dict[str, int] = {}
        self.errors = 0
        self._notify = self._n = None
        if self.enabled:
            try:
                from cysystemd import daemon
            except ImportError as e:
                raise RuntimeError(f"started by systemd (NOTIFY_SOCKET is set) but cysystemd is missing ({e}): "
                                   "pip install cysystemd, or use Type=simple without WatchdogSec") from None
            self._notify, self._n = daemon.notify, daemon.Notification

    def _send(self, kind: str, value: Any = None) -> None:
        if not self.enabled:
            return
        r = self._notify(getattr(self._n, kind), value)
        if isinstance(r, Exception) or (isinstance(r, int) and r < 0):
            self.errors += 1
        else:
            self.sent[kind] = self.sent.get(kind, 0) + 1

    def ready(self) -> None:
        self._send("READY")

    def watchdog(self) -> None:
        self._send("WATCHDOG")

    def status(self, text: str) -> None:
        self._send("STATUS", text.replace("\n", " ")[:200])

    def stopping(self) -> None:
        self._send("STOPPING")


class Supervisor(threading.Thread):
    """Watches the loop from beside it: watchdog pings, STATUS=, the periodic status line.

    ``snapshot()`` returns the loop's progress counters (``ticks``, ``skipped_ticks``,
    ``overruns``) and anything the status line shows; it runs on this thread.
    """

    def __init__(self, notifier: Notifier, ticks_per_s: float, snapshot: Callable[[], dict],
                 status_line: Callable[[dict, float], str] | None, status_every_s: float,
                 log: logging.Logger, clock: Callable[[], float] = time.monotonic,
                 window: Callable[[], bool] | None = None) -> None:
        super().__init__(name="rt-supervisor", daemon=True)
        self.notifier = notifier
        self.ticks_per_s = ticks_per_s
        self.snapshot = snapshot
        self.status_line = status_line
        self.status_every_s = status_every_s
        self.log = log
        self.clock = clock
        self.window = window              # Controller.idle_window: run in the loop's sleep, not across a wake-up
        wd = notifier.watchdog_s
        self.interval_s = min(1.0, wd / 3.0) if wd else 1.0
        self.pings = 0
        self.missed_pings = 0          # intervals in which the loop was not on time
        self.reported_tick_error = False
        self._halt = threading.Event()

    def halt(self) -> None:
        self._halt.set()

    def on_time(self, d_ticks: int, d_wall_s: float) -> bool:
        """Did the loop complete enough of the ticks that ``d_wall_s`` asks for?"""
        return d_ticks >= ON_TIME_FRACTION * self.ticks_per_s * d_wall_s

    def run(self) -> None:
        t_prev = self.clock()
        s = self.snapshot()
        ticks_prev = s["ticks"]
        next_status = t_prev + self.status_every_s if self.status_every_s > 0 else float("inf")
        while not self._halt.wait(self.interval_s):
            if self.window is not None:
                self.window()
            now = self.clock()
            s = self.snapshot()
            if self.on_time(s["ticks"] - ticks_prev, now - t_prev):
                self.notifier.watchdog()
                self.pings += 1
            else:
                self.missed_pings += 1
            t_prev, ticks_prev = now, s["ticks"]
            if s.get("tick_errors") and not self.reported_tick_error:
                self.reported_tick_error = True          # once; later ones are counted, not logged
                self.log.error(f"a tick raised: {s.get('first_tick_error', '?')}; the outputs say INVALID until a "
                               "clean tick (counted as tick_errors)", extra=_fields(s))
            if now >= next_status:
                next_status += self.status_every_s
                if self.status_line is not None:
                    line = self.status_line(s, now)
                    self.notifier.status(line)
                    self.log.info(line, extra=_fields(s))


def _fields(s: dict) -> dict:
    """Journal fields for a record (``RT_<NAME>``); cysystemd upper-cases them."""
    return {f"rt_{k}": v for k, v in s.items()
            if isinstance(v, (int, float, str)) and not isinstance(v, bool) and v != ""}


# --- 5: logging -------------------------------------------------------------------------
class _DroppingQueueHandler(logging.handlers.QueueHandler):
    """put_nowait, and a full queue counts a drop instead of printing a traceback."""

    def __init__(self, q: queue.Queue) -> None:
        super().__init__(q)
        self.dropped = 0

    def enqueue(self, record: logging.LogRecord) -> None:
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            self.dropped += 1


class _Listener(logging.handlers.QueueListener):
    """Stops within a bounded time even if its handler is stuck (a blocked stderr)."""

    def enqueue_sentinel(self) -> None:
        try:
            self.queue.put(self._sentinel, timeout=2.0)
        except queue.Full:
            pass

    def stop(self) -> None:
        if self._thread is not None:
            self.enqueue_sentinel()
            self._thread.join(2.0)
            self._thread = None


def _stderr_is_journal() -> bool:
    js = os.environ.get("JOURNAL_STREAM", "")
    if ":" not in js:
        return False
    try:
        st = os.fstat(sys.stderr.fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return js == f"{st.st_dev}:{st.st_ino}"


def setup_logging(target: str = "auto", vehicle_id: str = "", name: str = "rt",
                  prefix: str = "rt run") -> tuple[logging.Logger, Any]:
    """A logger whose records reach stderr or the journal from a listener thread.

    Returns ``(logger, listener)``; call ``listener.stop()`` at exit (it flushes).
    ``target``: ``auto`` (the journal when stderr is the journal stream), ``journal``, ``stderr``.
    """
    if target not in ("auto", "journal", "stderr"):
        raise ValueError(f"--log {target!r}: must be auto, journal or stderr")
    use_journal = target == "journal" or (target == "auto" and _stderr_is_journal())
    if use_journal:
        try:
            from cysystemd.journal import JournaldLogHandler
        except ImportError as e:
            if target == "journal":
                raise RuntimeError(f"--log journal needs cysystemd ({e}): pip install cysystemd") from None
            use_journal = False
    if use_journal:
        handler: logging.Handler = JournaldLogHandler(identifier=name)
        handler.setFormatter(logging.Formatter("%(message)s"))
    else:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(f"{prefix}: %(message)s"))
    log = logging.getLogger(name)
    log.handlers.clear()
    log.propagate = False
    log.setLevel(logging.INFO)
    qh = _DroppingQueueHandler(queue.Queue(maxsize=1000))
    vid = vehicle_id

    class _Vehicle(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            record.rt_vehicle_id = vid
            return True

    qh.addFilter(_Vehicle())
    log.addHandler(qh)
    listener = _Listener(qh.queue, handler, respect_handler_level=False)
    listener.start()
    log.rt_queue_handler = qh            # rt run reports qh.dropped
    log.rt_target = "journal" if use_journal else "stderr"
    return log, listener


# --- rt service: installing the deployment files ------------------------------------------
def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "service",
        description="Install what a gateway needs to run the controller as a systemd service: the unit "
                    "(Type=notify, watchdog, restart policy, a dedicated user with CAP_SYS_NICE for SCHED_FIFO, "
                    "hardening), the sysusers.d entry for that user, a sysctl drop-in for the CAN receive buffer, "
                    "systemd-networkd .network/.link files for the CAN interface (1 Mbit/s, bus-off restart, "
                    "txqueuelen) and /etc/rt/rt.toml from an example (never overwritten). It writes files and "
                    "prints the commands that activate them; it starts nothing itself.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s = p.add_subparsers(dest="service_command", metavar="{install,files}")
    i = s.add_parser("install", help="write the unit, sysusers, sysctl, network files and /etc/rt/rt.toml",
                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    i.add_argument("--root", default="/", help="install below this directory (a staging root or image)")
    i.add_argument("--exec", dest="exec_path", default=None,
                   help="the rt executable the unit starts (default: this installation's rt)")
    i.add_argument("--channel", default="can0", help="the CAN interface of the vehicle bus")
    i.add_argument("--config", default="defender110",
                   help="example config (by name) or TOML file that becomes /etc/rt/rt.toml if it does not exist")
    i.add_argument("--dry-run", action="store_true", help="say what would be written, write nothing")
    i.set_defaults(func=_install)
    f = s.add_parser("files", help="list the shipped deployment files and where they are")
    f.set_defaults(func=_files)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


#: shipped file -> where it goes below the root
TARGETS = {
    "rt.service": "etc/systemd/system/rt.service",
    "sysusers-rt.conf": "etc/sysusers.d/rt.conf",
    "sysctl-rt.conf": "etc/sysctl.d/60-rt.conf",
    "80-rt-can.network": "etc/systemd/network/80-rt-{channel}.network",
    "80-rt-can.link": "etc/systemd/network/80-rt-{channel}.link",
}


def render(name: str, exec_path: str, channel: str) -> str:
    """A shipped deployment file with this installation's executable and CAN interface."""
    from .resources import deploy_file

    text = deploy_file(name).read_text()
    if name == "rt.service":
        text = text.replace("ExecStart=/opt/rt/bin/rt ", f"ExecStart={exec_path} ")
    elif name.startswith("80-rt-can"):
        text = text.replace("Name=can0", f"Name={channel}").replace("can0", channel)
    return text


def _default_exec() -> str:
    exe = Path(sys.executable).with_name("rt")
    if exe.exists():
        return str(exe)
    return shutil.which("rt") or str(exe)


def _install(a: argparse.Namespace) -> int:
    import re

    from .config import ConfigError, load_config
    from .resources import example_config

    if not re.fullmatch(r"[A-Za-z0-9_.\-]{1,15}", a.channel):
        print(f"rt service install: --channel {a.channel!r} is not an interface name", file=sys.stderr)
        return 2
    exec_path = a.exec_path or _default_exec()
    if not os.path.isabs(exec_path):
        print(f"rt service install: --exec {exec_path!r} must be an absolute path (systemd needs one)", file=sys.stderr)
        return 2
    try:
        cfg_src = Path(a.config) if a.config.endswith(".toml") else example_config(a.config)
        load_config(cfg_src)                                 # never install a config that would not start
    except (ConfigError, FileNotFoundError) as e:
        print(f"rt service install: --config {a.config}: {e}", file=sys.stderr)
        return 2
    root = Path(a.root)
    plan: list[tuple[Path, str, str]] = []
    for name, target in TARGETS.items():
        plan.append((root / target.format(channel=a.channel), render(name, exec_path, a.channel), "write"))
    cfg_dst = root / "etc/rt/rt.toml"
    cfg_text = _with_channel(cfg_src.read_text(), a.channel)
    plan.append((cfg_dst, cfg_text, "keep" if cfg_dst.exists() else "write"))
    for path, text, action in plan:
        what = "exists, kept" if action == "keep" else ("would write" if a.dry_run else "wrote")
        if action == "write" and not a.dry_run:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
        print(f"{what:13s} {path}")
    print("\nthen, as root:\n"
          "  systemd-sysusers                         # the rt user\n"
          "  sysctl --system                          # net.core.rmem_max\n"
          "  networkctl reload && udevadm trigger -s net   # the CAN link (or the ip link commands in the .network file)\n"
          f"  rt doctor --config {cfg_dst}          # what is still missing\n"
          "  systemctl daemon-reload && systemctl enable --now rt\n"
          "  journalctl -u rt -f                      # its log, with RT_* fields (-o verbose)")
    return 0


def _with_channel(toml_text: str, channel: str) -> str:
    """The example config with [bus] on socketcan and the chosen channel."""
    import re

    if re.search(r"^\[bus\]", toml_text, flags=re.M):
        toml_text = re.sub(r'^(interface\s*=\s*)"[^"]*"', r'\1"socketcan"', toml_text, flags=re.M)
        return re.sub(r'^(channel\s*=\s*)"[^"]*"', rf'\1"{channel}"', toml_text, flags=re.M)
    return toml_text + f'\n[bus]\ninterface = "socketcan"\nchannel = "{channel}"\n'


def _files(a: argparse.Namespace) -> int:
    from .resources import deploy_file

    for name, target in TARGETS.items():
        print(f"{deploy_file(name)}  ->  /{target.format(channel='can0')}")
    return 0
