"""Train the shipped `tiny` checkpoint: guidance and planner side by side (one thread each on two cores).

The guidance run clusters the vocabulary first; the planner starts once OUT/vocabulary.npz exists so both
checkpoints carry the same vocabulary id. The best checkpoints are copied to checkpoints/<preset>/ and the
wall time of the whole training is printed and written to OUT/timing.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from perception.checkpoint import SHIPPED_DIR


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = __doc__
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--guidance-epochs", type=int, default=3)
    p.add_argument("--planner-epochs", type=int, default=2)
    p.add_argument("--no-install", action="store_true", help="do not copy into checkpoints/<preset>/")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    common = ["--preset", args.preset, "--data", args.data, "--out", str(out), "--seed", str(args.seed),
              "--threads", "1", "--no-progress"]
    mimir = [sys.executable, "-m", "runtime.cli", "train"]
    t0 = time.monotonic()
    with open(out / "guidance.log", "w") as glog, open(out / "planner.log", "w") as plog:
        guidance = subprocess.Popen([*mimir, "guidance", *common, "--epochs", str(args.guidance_epochs)],
                                    stdout=glog, stderr=subprocess.STDOUT)
        while not (out / "vocabulary.npz").exists():
            if guidance.poll() is not None:
                print(f"guidance training failed early; see {out / 'guidance.log'}", file=sys.stderr)
                return 1
            time.sleep(1.0)
        planner = subprocess.Popen([*mimir, "planner", *common, "--epochs", str(args.planner_epochs)],
                                   stdout=plog, stderr=subprocess.STDOUT)
        codes = {"guidance": guidance.wait(), "planner": planner.wait()}
    wall = time.monotonic() - t0
    timing = {"wall_s": wall, "exit_codes": codes, "guidance_epochs": args.guidance_epochs,
              "planner_epochs": args.planner_epochs, "seed": args.seed, "data": args.data}
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    print(f"trained guidance + planner in {wall / 60:.1f} min wall: {codes}")
    if any(codes.values()):
        return 1
    if not args.no_install:
        dest = SHIPPED_DIR / args.preset
        dest.mkdir(parents=True, exist_ok=True)
        for name in ("guidance.pt", "planner.pt", "vocabulary.npz"):
            shutil.copy2(out / name, dest / name)
        print(f"installed into {dest}")
    return 0
