"""Named CPU placements of the guidance and the planner for the benches: `none`, `units` (what deploy/systemd
declares) and stronger or weaker alternatives to compare in the same run (issue 14, parts 3 and 5)."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from runtime.placement import Placement, apply_to_process, current, without_unpermitted_realtime
from runtime.units import DEFAULT_UNITS_DIR, load_unit

GUIDANCE_UNIT = "mimir-slow-guidance.service"
PLANNER_UNIT = "mimir-fast-planner.service"
WORLD_UNIT = "mimir-world.service"


def unit_placements(units_dir: Path = DEFAULT_UNITS_DIR) -> dict[str, Placement]:
    """The placement the shipped units declare for the guidance, the planner and the world (a bench plays it)."""
    return {
        "guidance": load_unit(units_dir, GUIDANCE_UNIT).placement,
        "planner": load_unit(units_dir, PLANNER_UNIT).placement,
        "world": load_unit(units_dir, WORLD_UNIT).placement,
    }


def variant_placements(name: str) -> dict[str, Placement]:
    """Per role placement of a variant: `none`, `units` (as declared, whatever this user may apply of it),
    `launcher` (what `mimir launch` applies of the units for this user: without a permitted real-time policy
    neither it nor the pinning), or one of PLACEMENT_VARIANTS."""
    if name == "none":
        return {"guidance": Placement(), "planner": Placement(), "world": Placement()}
    if name == "units":
        return unit_placements()
    if name == "launcher":
        return without_unpermitted_realtime(unit_placements())[0]
    if name not in PLACEMENT_VARIANTS:
        raise ValueError(f"unknown placement variant {name!r} (none, units, launcher, "
                         f"{', '.join(PLACEMENT_VARIANTS)})")
    return {"world": Placement(), **PLACEMENT_VARIANTS[name]}


PLACEMENT_VARIANTS: dict[str, dict[str, Placement]] = {
    "affinity": {"guidance": Placement(cpus=(0,)), "planner": Placement(cpus=(1,))},
    "nice-10": {"guidance": Placement(nice=-10), "planner": Placement(nice=-10)},
    "affinity_nice-10": {"guidance": Placement(cpus=(0,), nice=-10), "planner": Placement(cpus=(1,), nice=-10)},
    "affinity_rr": {
        "guidance": Placement(cpus=(0,), policy="rr", priority=10),
        "planner": Placement(cpus=(1,), policy="rr", priority=10),
    },
}


def wrapper(p: Placement) -> list[str]:
    """`python -m` arguments that start a program with placement `p` (nothing for an empty placement)."""
    return [] if p.empty() else ["-m", "runtime.placement", *p.argv(), "--"]


@contextlib.contextmanager
def placed_self(p: Placement) -> Iterator[list[str]]:
    """Run the block with every thread of this process placed as `p` (a bench playing a unit), then put back
    what it had; yields the warnings."""
    if p.empty():
        yield []
        return
    before = current(0)
    warnings = apply_to_process(p, os.getpid())
    try:
        yield warnings
    finally:
        apply_to_process(before, os.getpid())
