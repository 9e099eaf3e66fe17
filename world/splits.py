"""Scenario names and the train / val / test / holdout seed ranges, fixed in one place.

Every command that generates or scores episodes takes `--seeds A:B` and `--scenarios a,b`; both are parsed
here so the error messages are the same everywhere. Ranges are half-open [start, stop) and disjoint, so a
seed can never leak from training into evaluation.
"""

from __future__ import annotations

SCENARIOS: tuple[str, ...] = (
    "highway",
    "merge",
    "exit",
    "roundabout",
    "intersection",
    "racetrack",
    "u-turn",
    "two-way",
)

# split -> (start, stop), half-open. `holdout` lies outside every other split (never used for tuning).
SPLIT_SEEDS: dict[str, tuple[int, int]] = {
    "train": (0, 100_000),
    "val": (100_000, 101_000),
    "test": (200_000, 201_000),
    "holdout": (900_000, 901_000),
}

SPLITS: tuple[str, ...] = tuple(SPLIT_SEEDS)


def seed_range(split: str) -> range:
    """The seeds of one split as a range."""
    if split not in SPLIT_SEEDS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    start, stop = SPLIT_SEEDS[split]
    return range(start, stop)


def split_of_seed(seed: int) -> str | None:
    """Which split a seed belongs to, or None if it lies in no split."""
    for name, (start, stop) in SPLIT_SEEDS.items():
        if start <= seed < stop:
            return name
    return None


def parse_seeds(text: str) -> range:
    """Parse `A:B` (half-open, A < B, both >= 0) or a single seed `A` into a range."""
    raw = text.strip()
    if not raw:
        raise ValueError("empty --seeds; expected A:B, e.g. 0:100")
    parts = raw.split(":")
    if len(parts) > 2:
        raise ValueError(f"bad --seeds {text!r}; expected A:B, e.g. 0:100")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise ValueError(f"bad --seeds {text!r}; A and B must be integers, e.g. 0:100") from None
    start = values[0]
    stop = values[1] if len(values) == 2 else start + 1
    if start < 0:
        raise ValueError(f"bad --seeds {text!r}; seeds must be >= 0")
    if stop <= start:
        raise ValueError(f"bad --seeds {text!r}; B must be greater than A (the range is half-open)")
    return range(start, stop)


def parse_scenarios(text: str) -> tuple[str, ...]:
    """Parse `a,b` (or `all`) into known scenario names, in the given order, without duplicates."""
    raw = text.strip()
    if raw == "all":
        return SCENARIOS
    names = [n.strip() for n in raw.split(",") if n.strip()]
    if not names:
        raise ValueError("empty --scenarios; expected a comma list such as highway,merge or 'all'")
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        raise ValueError(f"unknown scenario(s) {', '.join(unknown)}; choose from {', '.join(SCENARIOS)}")
    return tuple(dict.fromkeys(names))
