"""Local-only zenoh sessions (docs/reliability.md): never zenoh's defaults, which scout on multicast and listen on
every interface.

Topology: a loopback peer mesh. Each stack node listens on its own port `base_port + NODE_INDEX[node]` on
127.0.0.1 (or on a unix socket in a directory) and connects to every other node's endpoint; zenoh retries
connects to endpoints not up yet, so start order does not matter and a restarted node rejoins by itself.
Tools (`mimir stats`, tests, benchmarks) connect without listening.

Closed by default: the shipped units set `MIMIR_ZENOH_UNIX_DIR=%t/mimir`, their `RuntimeDirectory=mimir`
with `RuntimeDirectoryMode=0700`, so under `mimir launch` / `mimir demo` (and systemd) the stack has no TCP
listener at all and only the owning user can reach its sockets. Loopback TCP is the explicit option: an
explicitly set `MIMIR_ZENOH_BASE_PORT` (what `--tcp` sets) wins over the unix directory.
"""

from __future__ import annotations

import json
import os
import random
import socket
from dataclasses import dataclass

import zenoh

NODE_INDEX = {"world": 0, "slow_guidance": 1, "fast_planner": 2, "recorder": 3}
DEFAULT_BASE_PORT = 7447
BASE_PORT_ENV = "MIMIR_ZENOH_BASE_PORT"
UNIX_DIR_ENV = "MIMIR_ZENOH_UNIX_DIR"
RUNTIME_SUBDIR = "mimir"  # the units' RuntimeDirectory=: the sockets live in <runtime root>/mimir/
_SUN_PATH_MAX = 107  # sockaddr_un.sun_path is 108 bytes with the terminating NUL


def unix_dir_in(runtime_root: str | os.PathLike[str]) -> str:
    """Where a stack keeps its sockets under a runtime root (%t/mimir; the Supervisor's `runtime_root`)."""
    return os.path.join(os.path.abspath(runtime_root), RUNTIME_SUBDIR)


@dataclass(frozen=True)
class LocalNetwork:
    """Where the stack's nodes listen: loopback TCP ports from `base_port`, or unix sockets in `unix_dir`."""

    base_port: int = DEFAULT_BASE_PORT
    unix_dir: str | None = None
    shared_memory: bool = True
    lease_ms: int = 2000  # a hung (SIGSTOPped) peer's liveliness token expires after about this long

    @classmethod
    def from_env(cls) -> LocalNetwork:
        port = os.environ.get(BASE_PORT_ENV)
        if port is not None and not (port.isdigit() and 1024 <= int(port) <= 65000):
            raise ValueError(f"{BASE_PORT_ENV}={port!r} must be a port number in 1024..65000")
        if port:  # TCP asked for explicitly: it wins over the units' default unix directory
            return cls(base_port=int(port))
        return cls(unix_dir=os.environ.get(UNIX_DIR_ENV) or None)

    def endpoint(self, node: str) -> str:
        if node not in NODE_INDEX:
            raise ValueError(f"unknown node {node!r}; nodes are {sorted(NODE_INDEX)}")
        if self.unix_dir:
            path = os.path.join(os.path.abspath(self.unix_dir), node + ".sock")
            if len(os.fsencode(path)) > _SUN_PATH_MAX:
                raise ValueError(f"unix socket path {path} is longer than {_SUN_PATH_MAX} bytes; use a shorter "
                                 "run directory (--run-dir / --out) or --tcp")
            return f"unixsock-stream/{path}"
        return f"tcp/127.0.0.1:{self.base_port + NODE_INDEX[node]}"

    def config(self, node: str | None) -> zenoh.Config:
        """Config for `node` (listens on its endpoint) or for a tool (node None: connect only)."""
        listen = [self.endpoint(node)] if node is not None else []
        connect = [self.endpoint(n) for n in NODE_INDEX if n != node]
        return local_config(listen, connect, shared_memory=self.shared_memory, lease_ms=self.lease_ms)


# How long a put waits for room in a full transmit queue before zenoh drops it (zenoh's default is 1 ms). The
# queue holds 2 batches per priority; with 2 cores shared by 4 processes its TX task is often not scheduled
# within 1 ms of a burst of puts, and the message (a plan, a truth) was lost with nothing counting it. 20 ms is
# well inside a frame period; fragmented (large) messages already wait up to 50 ms (zenoh's default).
DROP_WAIT_US = 20_000


def local_config(
    listen: list[str], connect: list[str], *, shared_memory: bool = True, lease_ms: int = 2000
) -> zenoh.Config:
    """A peer config with scouting off and explicit loopback/unix endpoints; refuses any other address."""
    for ep in [*listen, *connect]:
        check_local_endpoint(ep)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(False))
    cfg.insert_json5("scouting/gossip/enabled", json.dumps(False))
    cfg.insert_json5("listen/endpoints", json.dumps(listen))  # [] explicitly: the default is tcp/[::]:0
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    cfg.insert_json5("adminspace/enabled", json.dumps(False))
    cfg.insert_json5("transport/shared_memory/enabled", json.dumps(shared_memory))
    cfg.insert_json5("transport/link/tx/lease", json.dumps(lease_ms))
    cfg.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", json.dumps(DROP_WAIT_US))
    return cfg


def check_local_endpoint(endpoint: str) -> None:
    if endpoint.startswith("unixsock-stream/"):
        return
    if endpoint.startswith("tcp/127.") or endpoint.startswith("tcp/localhost:"):
        return
    raise ValueError(f"endpoint {endpoint!r} is not loopback or a unix socket (docs/reliability.md)")


def open_session(network: LocalNetwork, node: str | None) -> zenoh.Session:
    if network.unix_dir:
        os.makedirs(network.unix_dir, mode=0o700, exist_ok=True)  # only if the launcher did not make it
        if node is not None:  # a socket file left by a killed predecessor blocks the listen
            path = network.endpoint(node).split("/", 1)[1]
            if os.path.exists(path):
                os.unlink(path)
    try:
        return zenoh.open(network.config(node))
    except zenoh.ZError as exc:  # e.g. the listen port is taken by another stack: one line, not a traceback
        where = network.endpoint(node) if node is not None else "its peers"
        first = (str(exc).splitlines() or ["?"])[0].split(" at /")[0]
        raise ValueError(f"cannot open the zenoh session of {node or 'a tool'} on {where}: {first}") from None


def check_ports_free(base_port: int, span: int = len(NODE_INDEX)) -> None:
    """One-line ValueError when a port of the stack's TCP range is already taken (another stack, another app)."""
    for port in range(base_port, base_port + span):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError as exc:
                raise ValueError(f"port 127.0.0.1:{port} of the stack's range {base_port}..{base_port + span - 1} "
                                 f"is already in use ({exc.strerror}); pick another base port, or leave TCP out "
                                 "for the default unix sockets") from None


def free_base_port(span: int = len(NODE_INDEX)) -> int:
    """A base port whose `span` consecutive loopback ports are free right now (bind-tested), so that several
    stacks (demos, tests, benchmarks) can share one machine."""
    rng = random.Random()
    for _ in range(200):
        base = rng.randint(20000, 60000)
        socks: list[socket.socket] = []
        try:
            for port in range(base, base + span):
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(s)
                s.bind(("127.0.0.1", port))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free range of loopback ports found")
