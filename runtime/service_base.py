"""What the service processes share: command-line options, model factories, readiness and the main loop."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Callable
from typing import Any

from runtime import sdnotify
from runtime.node import Node
from runtime.transport import LocalNetwork

log = logging.getLogger("mimir.service")

MODES = ("lockstep", "realtime")


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--namespace", default="default", help="key expressions live under mimir/<namespace>/")
    parser.add_argument("--mode", choices=MODES, default="lockstep", help="scheduling mode (DESIGN section 6)")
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
    """Tell the supervisor we are ready, ping its watchdog while healthy, and block until SIGTERM/SIGINT."""
    node.install_signal_handlers()
    watchdog = sdnotify.Watchdog(healthy or (lambda: True))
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
