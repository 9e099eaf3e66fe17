"""The `mimir` command line: one console script, subcommands imported lazily so `--help` stays fast.

Each subcommand lives in its owner's module as `add_arguments(parser)` and `run(args) -> int`; this file
only maps names to modules. A `CliError` (or ValueError/FileNotFoundError, or a runtime.workers.JobError) becomes a
one-line message and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import sys

# name -> (module, help). Nested commands ("world dataset") use a space.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("mimir.demo", "drive scenarios closed-loop with the shipped checkpoint and write runs/<stamp>/"),
    "launch": ("runtime.launcher", "start the units in deploy/systemd/ under the built-in supervisor"),
    "world dataset": ("world.dataset", "generate expert logs and a sharded training dataset"),
    "world expert": ("world.logs", "expert rollouts: dropped episodes and comfort (p99 lat acc, yaw rate, jerk)"),
    "world calibrate": ("mimir.calibrate", "PDMS/EPDMS of expert, reference, CV and stop per scenario"),
    "data navsim": ("datasources.openscene", "convert OpenScene/NAVSIM logs and sensor blobs into dataset shards"),
    "navsim score": ("training.navsim_score", "score a planner on converted NAVSIM scenes: upstream NAVSIM's "
                     "pdm_score where installed, else the proxy; write the submission pickle"),
    "train": ("training.train", "train guidance, planner or a baseline for a preset"),
    "eval": ("training.evaluate", "score a planner on a protocol and split"),
    "ablate": ("training.ablate", "the paper's ablation tables"),
    "bench": (
        "mimir.bench.command",
        "per-module FPS, extrapolation, codec, transport, sensor, inference and recorder benchmarks; --json",
    ),
    "chaos": ("mimir.longrun", "the real stack for minutes under seeded random faults; invariants counted"),
    "soak": (
        "mimir.longrun",
        "the real stack for minutes: RSS growth, FPS drift, restarts, a plan per frame "
        "(--standins: stand-in models and a synthetic world)",
    ),
    "checkpoint train": (
        "training.make_checkpoint",
        "train the shipped checkpoint (guidance, then the planner on its goals)",
    ),
    "checkpoint score-head": (
        "training.score_head",
        "train a diffusion planner's per-candidate score head on its own candidates, scored by the world's scorer",
    ),
    "checkpoint dagger": (
        "training.dagger",
        "one DAgger round's data: a planner's own closed-loop states, labelled by pdm-closed, as a dataset",
    ),
    "checkpoint convert": ("training.checkpoint_cli", "rewrite trusted legacy pickle checkpoints as safetensors"),
    "checkpoint check": ("training.checkpoint_cli", "verify checkpoint files (format, digest, vocabulary)"),
    "onnx export": ("mimir.onnx_export", "export the networks' ONNX graphs for `--runtime onnx` ahead of time"),
    "record": ("runtime.recorder", "record a live stack to MCAP"),
    "replay": ("mimir.replay", "replay a recording through one node and compare its outputs"),
    "mcap recover": ("runtime.recording_read", "salvage an unfinished MCAP file"),
    "stats": ("mimir.stats", "live per-module FPS/latency table from the stats topics"),
    "viz": ("mimir.viz", "BEV pictures from a recording"),
    "service": ("mimir.services", "run one node process (world, slow_guidance, fast_planner, recorder)"),
}


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def _build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, str | None]:
    parser = argparse.ArgumentParser(prog="mimir", description="Mimir real-time driving runtime")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    chosen: str | None = None
    words = [a for a in argv if not a.startswith("-")]
    for name, (module, help_text) in COMMANDS.items():
        parts = name.split()
        if len(parts) == 1:
            p = sub.add_parser(parts[0], help=help_text, description=help_text)
        else:
            if parts[0] not in groups:
                g = sub.add_parser(parts[0], help=f"{parts[0]} commands")
                groups[parts[0]] = g.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
            p = groups[parts[0]].add_parser(parts[1], help=help_text, description=help_text)
        p.set_defaults(_command=name)
        if words[: len(parts)] == parts:
            chosen = name
            add = importlib.import_module(module).add_arguments
            # a command that builds its options from the command line (`service`: the chosen node's) gets it
            if "argv" in inspect.signature(add).parameters:
                add(p, argv)
            else:
                add(p)
    return parser, chosen


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, chosen = _build_parser(argv)
    args = parser.parse_args(argv)
    if chosen is None or not hasattr(args, "_command"):
        parser.print_help()
        return 2
    module = importlib.import_module(COMMANDS[args._command][0])
    from runtime.workers import JobError  # a run that cannot go on (runtime/workers.py): one line too

    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("mimir: interrupted", file=sys.stderr)
        return 130
    except (CliError, ValueError, FileNotFoundError, JobError) as exc:
        print(f"mimir {args._command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    # `python -m mimir.cli` runs this file as __main__: use the imported module's main so that its CliError
    # is the one the subcommands raise (else theirs is another class and escapes as a traceback)
    from mimir.cli import main as _main

    sys.exit(_main())
