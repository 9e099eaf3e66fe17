"""sd_notify(3) for the services: readiness, status and watchdog pings over $NOTIFY_SOCKET.

The services send these themselves, so they behave the same under real systemd and under the built-in
supervisor (`mimir launch`, runtime.launcher). The protocol is one datagram of newline-separated
KEY=VALUE lines to the AF_UNIX socket named in $NOTIFY_SOCKET ('@' = Linux abstract namespace).
Without $NOTIFY_SOCKET every call is a no-op returning False, so a service started by hand just runs.
"""

from __future__ import annotations

import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from types import TracebackType

__all__ = [
    "Progress", "Watchdog", "all_moved", "install_fault_hooks", "notify", "ready", "status", "stopping",
    "watchdog_interval_s", "watchdog_ping",
]


def _socket_address() -> str | None:
    """The address from $NOTIFY_SOCKET in the form socket.connect wants, or None if unusable."""
    address = os.environ.get("NOTIFY_SOCKET", "")
    if not address:
        return None
    if address.startswith("@"):
        return "\0" + address[1:]
    if address.startswith("/"):
        return address
    return None  # vsock:CID:PORT and anything else: not supported here


def notify(state: str) -> bool:
    """Send one sd_notify message (e.g. "READY=1\\nSTATUS=up"); True if it was handed to the socket.

    Never raises for a missing or dead supervisor: a service must not crash because nobody listens.
    """
    address = _socket_address()
    if address is None or not state:
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.connect(address)
            sock.sendall(state.encode("utf-8"))
    except OSError:
        return False
    return True


def _one_line(text: str) -> str:
    """STATUS= is a single line; newlines would start new assignments."""
    return " ".join(text.split())


def ready(status: str = "") -> bool:
    """Tell the supervisor the service is up (Type=notify units are 'starting' until this)."""
    message = "READY=1"
    if status:
        message += "\nSTATUS=" + _one_line(status)
    return notify(message)


def status(text: str) -> bool:
    """Free-form one-line status shown by `systemctl status` / the launcher's status table."""
    return notify("STATUS=" + _one_line(text))


def stopping(text: str = "") -> bool:
    """Tell the supervisor a clean shutdown has begun (so a slow exit is not mistaken for a hang)."""
    message = "STOPPING=1"
    if text:
        message += "\nSTATUS=" + _one_line(text)
    return notify(message)


def watchdog_ping() -> bool:
    """Keep-alive for WatchdogSec=; send at least every watchdog_interval_s() / 2."""
    return notify("WATCHDOG=1")


def watchdog_interval_s() -> float | None:
    """The watchdog timeout from $WATCHDOG_USEC in seconds, or None when no watchdog is expected.

    As sd_watchdog_enabled(3): $WATCHDOG_PID, when set, must be this process (a child that inherited
    the environment must not ping on its parent's behalf).
    """
    usec = os.environ.get("WATCHDOG_USEC", "")
    pid = os.environ.get("WATCHDOG_PID", "")
    try:
        value = int(usec)
    except ValueError:
        return None
    if value <= 0:
        return None
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    return value / 1e6


class Watchdog:
    """Background thread that pings the watchdog at half the interval while the main loop is alive.

    The ping comes from a thread, so a thread alone would hide a hung main loop; pings therefore only go
    out while `healthy()` is true. The default `healthy` is "beat() was called within the watchdog
    interval", so a main loop calls `beat()` once per iteration and a stuck loop stops the pings, which
    makes the supervisor kill and restart the process. Does nothing when no watchdog is configured.
    """

    def __init__(
        self,
        healthy: Callable[[], bool] | None = None,
        interval_s: float | None = None,
    ) -> None:
        if interval_s is not None and interval_s <= 0:
            raise ValueError(f"watchdog interval must be > 0 s, got {interval_s}")
        self.interval_s = interval_s if interval_s is not None else watchdog_interval_s()
        self._healthy = healthy
        self._last_beat = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.pings_sent = 0

    @property
    def enabled(self) -> bool:
        """True when a watchdog interval is known (from the environment or given)."""
        return self.interval_s is not None

    def beat(self) -> None:
        """Record that the main loop made progress."""
        self._last_beat = time.monotonic()

    def is_healthy(self) -> bool:
        """The custom callback if given, else 'a beat within the watchdog interval'."""
        if self._healthy is not None:
            try:
                return bool(self._healthy())
            except Exception:
                return False
        assert self.interval_s is not None
        return time.monotonic() - self._last_beat < self.interval_s

    def start(self) -> Watchdog:
        """Start pinging (idempotent; a no-op without a watchdog interval)."""
        if not self.enabled or self._thread is not None:
            return self
        self._stop.clear()
        self._last_beat = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="sd-watchdog", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop pinging and join the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def _run(self) -> None:
        assert self.interval_s is not None
        period = self.interval_s / 2.0
        while not self._stop.is_set():
            if self.is_healthy() and watchdog_ping():
                self.pings_sent += 1
            self._stop.wait(period)

    def __enter__(self) -> Watchdog:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


FAULT_HOOKS_ENV = "MIMIR_FAULT_HOOKS"  # "1": SIGUSR2 freezes every loop at its next beat (tests only)
_frozen = threading.Event()


class Progress:
    """How far one loop of a service got, for a watchdog that watches the loop rather than the process.

    The loop calls `beat()` once per iteration, and at least every second while it waits; work that may
    legitimately take longer (a frame through a network, scoring an episode) runs inside `busy(limit_s)`.
    The watchdog thread asks `moved()` before each ping: true when the loop beat since the previous question,
    or is inside `busy` for less than its limit. A loop that stops (a deadlock, a call that never returns)
    stops the pings although the process and its watchdog thread live on."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._count = 0
        self._seen = 0
        self._busy_until: float | None = None

    def beat(self) -> None:
        if _frozen.is_set():  # the fault hook: this loop stops here, the rest of the process runs on
            threading.Event().wait()
        self._count += 1

    @contextmanager
    def busy(self, limit_s: float) -> Iterator[None]:
        self._busy_until = time.monotonic() + limit_s
        try:
            yield
        finally:
            self._busy_until = None
            self.beat()

    def moved(self) -> bool:
        count, busy_until = self._count, self._busy_until
        moved = count != self._seen or (busy_until is not None and time.monotonic() < busy_until)
        self._seen = count
        return moved


def all_moved(loops: Iterable[Progress]) -> bool:
    """Whether every loop moved since the last check (each one is asked, so each one's mark advances)."""
    return all([p.moved() for p in loops])


def install_fault_hooks() -> bool:
    """With $MIMIR_FAULT_HOOKS=1: SIGUSR2 freezes every Progress loop at its next beat (how a test stops a
    service's loops without stopping the process). Off by default; True when installed."""
    if os.environ.get(FAULT_HOOKS_ENV) != "1":
        return False
    signal.signal(signal.SIGUSR2, lambda *_: _frozen.set())
    return True
