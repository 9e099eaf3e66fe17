"""The live view: a Foxglove WebSocket server (Foxglove SDK) on loopback, fed the recorder's viz messages.

Off by default (`mimir demo --live`, `mimir launch --live`, `mimir service recorder --live-port P`). It serves
the same channels, names and bytes as `session.mcap`, so the shipped layout works for both. A viewer that
reads slower than we log loses the oldest messages of its own small backlog (the SDK's per-client
`message_backlog_size`); nothing queues up in the recorder and nothing waits for a viewer.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import ipaddress
import os
import socket
from typing import Any

import foxglove

from runtime.foxglove import VizMessage

LIVE_PORT_ENV = "MIMIR_LIVE_PORT"  # set by `mimir launch --live`; read by the recorder unit
DEFAULT_LIVE_PORT = 8765  # Foxglove's default for ws://
BACKLOG = 16  # per viewer: at most ~1 s of frames at our rates, then the oldest are dropped


def check_loopback(host: str) -> str:
    """The live view is local-only: refuse anything but a loopback address, with one clear line."""
    try:
        if ipaddress.ip_address(host).is_loopback:
            return host
    except ValueError:
        pass
    raise ValueError(f"the live view binds to loopback only (127.0.0.1 or ::1), not {host!r}")


def check_port(port: int) -> int:
    if not isinstance(port, int) or isinstance(port, bool) or not 0 <= port <= 65535:
        raise ValueError(f"--live-port must be a port number in 0..65535 (0: any free port), got {port!r}")
    return port


def port_from_env(default: int | None = None) -> int | None:
    """MIMIR_LIVE_PORT as a port, `default` when unset; a bad value is a one-line error."""
    raw = os.environ.get(LIVE_PORT_ENV, "").strip()
    if not raw:
        return default
    if not raw.isdigit():
        raise ValueError(f"{LIVE_PORT_ENV}={raw!r} must be a port number")
    return check_port(int(raw))


RECORDER_UNIT = "mimir-recorder.service"


def add_live_arguments(parser: argparse.ArgumentParser) -> None:
    """`--live [--live-port P]` for `mimir demo` and `mimir launch`."""
    parser.add_argument(
        "--live",
        action="store_true",
        help="serve a Foxglove live view on ws://127.0.0.1:PORT (loopback only; off by default)",
    )
    parser.add_argument(
        "--live-port",
        type=int,
        default=None,
        metavar="PORT",
        help=f"port of the live view (default {DEFAULT_LIVE_PORT}; implies --live)",
    )


def live_port_of(args: argparse.Namespace) -> int | None:
    """The requested live-view port, checked free on 127.0.0.1 before any process starts; None when off."""
    if not args.live and args.live_port is None:
        return None
    port = check_port(DEFAULT_LIVE_PORT if args.live_port is None else args.live_port)
    if port == 0:
        raise ValueError("--live-port must be a fixed port in 1..65535 here, so the viewer knows where to connect")
    if port:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError as exc:
                why = "in use" if exc.errno == errno.EADDRINUSE else (exc.strerror or str(exc))
                raise ValueError(f"live view port 127.0.0.1:{port} is {why}; pick another with --live-port") from None
    return port


def with_live(profile: Any, port: int) -> Any:
    """The launch profile with the recorder unit serving the live view on `port`."""
    args = dict(profile.unit_args)
    args[RECORDER_UNIT] = (*args.get(RECORDER_UNIT, ()), "--live-port", str(port))
    return dataclasses.replace(profile, unit_args=args)


class LiveView:
    """One SDK context with a WebSocket server; channels are created on first use from the VizMessage schema."""

    def __init__(
        self, port: int = DEFAULT_LIVE_PORT, host: str = "127.0.0.1", backlog: int = BACKLOG, name: str = "mimir"
    ) -> None:
        check_loopback(host)
        check_port(port)
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name=name, host=host, port=port, context=self.context, message_backlog_size=backlog
            )
        except Exception as exc:  # the SDK raises its own error type (e.g. port in use)
            raise ValueError(f"cannot start the live view on {host}:{port}: {exc}") from None
        self.host = host
        self._channels: dict[str, foxglove.Channel] = {}

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def log(self, topic: str, msg: VizMessage, log_time_ns: int) -> None:
        """Log one message (non-blocking: the SDK drops for slow viewers); `topic` is the full topic name."""
        channel = self._channels.get(topic)
        if channel is None:
            schema = foxglove.Schema(name=msg.schema_name, encoding=msg.schema_encoding, data=msg.schema_data)
            channel = foxglove.Channel(
                topic, schema=schema, message_encoding=msg.message_encoding, context=self.context
            )
            self._channels[topic] = channel
        channel.log(msg.data, log_time=log_time_ns)

    def close(self) -> None:
        self.server.stop()
        for channel in self._channels.values():
            channel.close()
        self._channels.clear()
