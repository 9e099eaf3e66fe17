"""`mimir service NODE`: run one node process (what the systemd units and the launcher start)."""

from __future__ import annotations

import argparse
import importlib
import sys

SERVICE_MODULES = {
    "world": "world.service",
    "slow_guidance": "slow_guidance.service",
    "fast_planner": "fast_planner.service",
    "recorder": "runtime.recorder",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="node", metavar="NODE", required=True)
    for name, module in SERVICE_MODULES.items():
        p = sub.add_parser(name, help=f"run the {name} node")
        if name in sys.argv[1:]:  # import only the chosen node's module (model imports are slow)
            importlib.import_module(module).add_arguments(p)


def run(args: argparse.Namespace) -> int:
    return int(importlib.import_module(SERVICE_MODULES[args.node]).run(args) or 0)
