"""What the service processes share: command-line options, model factories, frame bookkeeping, readiness and the
main loop."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from runtime import sdnotify
from runtime.node import HANDLER_STUCK_AFTER_S, Node
from runtime.transport import LocalNetwork
from schemas.messages import SensorFrame

log = logging.getLogger("mimir.service")

MODES = ("lockstep", "realtime")
STUCK_AFTER_S = HANDLER_STUCK_AFTER_S  # one frame's work longer than this stops the watchdog pings


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--namespace", default="default", help="key expressions live under mimir/<namespace>/")
    parser.add_argument("--mode", choices=MODES, default="lockstep", help="scheduling mode (docs/runtime.md)")
    parser.add_argument("--every-k", type=int, default=2, help="guidance on frames n %% k == 0 (0 = free-running)")
    parser.add_argument("--base-port", type=int, default=None, help="first loopback port of the node mesh")
    parser.add_argument("--unix-dir", default=None, help="use unix sockets in this directory instead of TCP")
    parser.add_argument("--no-shm", action="store_true", help="disable zenoh shared memory")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 when two models share 2 cores)")
    parser.add_argument("--log-level", default="INFO")


def network_from_args(args: argparse.Namespace) -> LocalNetwork:
    """--unix-dir, else an explicit --base-port (TCP), else the environment (the units' unix directory)."""
    if args.unix_dir:
        return LocalNetwork(unix_dir=args.unix_dir, shared_memory=not args.no_shm)
    if args.base_port is not None:
        return LocalNetwork(base_port=args.base_port, shared_memory=not args.no_shm)
    env = LocalNetwork.from_env()
    return LocalNetwork(base_port=env.base_port, unix_dir=env.unix_dir, shared_memory=not args.no_shm)


def setup_process(args: argparse.Namespace, name: str) -> None:
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))


def set_torch_threads(n: int) -> None:
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(max(1, n))


def load_factory(spec: str) -> Callable[..., Any]:
    """'package.module:function' -> the function (how tests plug deterministic stand-in models)."""
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise ValueError(f"model factory {spec!r} must look like 'package.module:function'")
    try:
        return getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"cannot load model factory {spec!r}: {exc}") from None


def serve(node: Node, ready_status: str, healthy: Callable[[], bool] | None = None) -> None:
    """Tell the supervisor we are ready, ping its watchdog while healthy (default: the node's subscription
    workers made progress since the last ping), and block until SIGTERM/SIGINT."""
    node.install_signal_handlers()
    watchdog = sdnotify.Watchdog(healthy or node.loops_moved)
    watchdog.start()
    sdnotify.ready(ready_status)
    log.info("%s ready: %s", node.name, ready_status)
    try:
        while not node.wait(1.0):
            pass
    finally:
        sdnotify.notify("STOPPING=1")
        watchdog.stop()
        node.close()


class FrameService:
    """The part of a frame-driven service that is not its work: which frames it takes, and whether it is stuck.

    A frame not newer than the last one is rejected as stale, unless it starts a new episode (another episode
    number, or frame 0 again after a world restart); frames skipped within an episode count as dropped.
    `healthy` (the watchdog's question, once per ping) is false when a subscription worker made no progress
    since the last ping, or while one frame's work (inside `busy()`) has run longer than STUCK_AFTER_S.
    """

    def __init__(self, node: Node) -> None:
        self.node = node
        self._busy_since: float | None = None
        self._last_frame = -1
        self._last_episode: int | None = None

    def healthy(self) -> bool:
        loops = self.node.loops_moved()
        busy = self._busy_since
        return loops and (busy is None or time.monotonic() - busy < STUCK_AFTER_S)

    @contextmanager
    def busy(self) -> Iterator[None]:
        self._busy_since = time.monotonic()
        try:
            yield
        finally:
            self._busy_since = None

    def admit(self, frame: SensorFrame) -> bool | None:
        """Count one incoming frame: None when it is stale (rejected), else whether it starts a new episode."""
        stats = self.node.stats
        stats.frames_in += 1
        new_episode = self._last_episode is not None and (frame.episode != self._last_episode or frame.frame_id == 0)
        if not new_episode and frame.frame_id <= self._last_frame:
            self.node.reject("stale_frame", "sensors/frame", f"frame {frame.frame_id} after {self._last_frame}")
            return None
        if not new_episode and self._last_frame >= 0 and frame.frame_id > self._last_frame + 1:
            stats.frames_dropped += frame.frame_id - self._last_frame - 1
        self._last_frame = frame.frame_id
        self._last_episode = frame.episode
        return new_episode
