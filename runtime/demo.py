"""`mimir demo`: the main job (closed-loop driving on the shipped checkpoint). Not built yet."""

from __future__ import annotations

import argparse

from runtime.cli import CliError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs")


def run(args: argparse.Namespace) -> int:
    raise CliError("the demo is not built yet (it needs the world, the networks and a shipped checkpoint)")
