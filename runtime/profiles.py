"""Launch profiles (deploy/profiles/*.toml): which units a launch starts, with extra arguments and environment.

A unit that runs `mimir service NODE` must name a process of schemas.service_table.PROCESSES, so the launcher's
process set is the table's."""


from __future__ import annotations

import shlex
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser under its PyPI name
    import tomli as tomllib  # type: ignore[no-redef]

from runtime.units import DEFAULT_UNITS_DIR, REPO_ROOT, Unit, load_units
from schemas.service_table import PROCESSES, process_of_unit

DEFAULT_PROFILES_DIR = REPO_ROOT / "deploy" / "profiles"


@dataclass(frozen=True)
class Profile:
    """Which units a launch starts, with per-unit extra ExecStart arguments and environment."""

    name: str
    description: str
    units: tuple[str, ...]
    env: Mapping[str, str] = field(default_factory=dict)
    unit_args: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    unit_env: Mapping[str, Mapping[str, str]] = field(default_factory=dict)


def load_profile(path: Path) -> Profile:
    """Parse a profile TOML: `units = [...]`, optional `[env]`, `[unit."<name>"] args=[...] env={...}`."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from None
    units = data.get("units")
    if not isinstance(units, list) or not units or not all(isinstance(u, str) for u in units):
        raise ValueError(f"{path}: 'units' must be a non-empty list of unit names")
    env = data.get("env", {})
    if not isinstance(env, dict):
        raise ValueError(f"{path}: [env] must be a table of strings")
    unit_args: dict[str, tuple[str, ...]] = {}
    unit_env: dict[str, dict[str, str]] = {}
    for name, table in (data.get("unit") or {}).items():
        if not isinstance(table, dict):
            raise ValueError(f"{path}: [unit.\"{name}\"] must be a table")
        args = table.get("args", [])
        if not isinstance(args, list) or not all(isinstance(a, str) for a in args):
            raise ValueError(f"{path}: unit {name}: 'args' must be a list of strings")
        overrides = table.get("env", {})
        if not isinstance(overrides, dict):
            raise ValueError(f"{path}: unit {name}: 'env' must be a table")
        unit_args[name] = tuple(args)
        unit_env[name] = {str(k): str(v) for k, v in overrides.items()}
    return Profile(
        name=str(data.get("name", path.stem)),
        description=str(data.get("description", "")),
        units=tuple(units),
        env={str(k): str(v) for k, v in env.items()},
        unit_args=unit_args,
        unit_env=unit_env,
    )


def resolve_profile(name_or_path: str, profiles_dir: Path = DEFAULT_PROFILES_DIR) -> Profile:
    """A profile by name (deploy/profiles/<name>.toml) or by path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = profiles_dir / f"{name_or_path}.toml"
    if not path.is_file():
        available = sorted(p.stem for p in profiles_dir.glob("*.toml")) if profiles_dir.is_dir() else []
        raise ValueError(f"no launch profile {name_or_path!r} (available: {', '.join(available) or 'none'})")
    return load_profile(path)


def service_node(unit: Unit) -> str | None:
    """The node a unit runs with `mimir service NODE`, or None when its command is something else."""
    words = shlex.split(unit.exec_start)
    for i, word in enumerate(words[:-1]):
        if Path(word).name == "mimir" and words[i + 1] == "service" and i + 2 < len(words):
            return words[i + 2]
    return None


def check_processes(units: list[Unit]) -> None:
    """ValueError unless every `mimir service NODE` unit is the table's unit of a table process."""
    for unit in units:
        node = service_node(unit)
        if node is None:
            continue
        if node not in PROCESSES:
            raise ValueError(f"{unit.name} runs `mimir service {node}`, which is not a process of "
                             f"schemas.service_table.PROCESSES ({', '.join(PROCESSES)})")
        table_unit = process_of_unit(unit.name)
        if table_unit is not None and table_unit.name != node:
            raise ValueError(f"{unit.name} runs node {node!r} but the process table gives it {table_unit.name!r}")


def units_for_profile(profile: Profile, units_dir: Path = DEFAULT_UNITS_DIR) -> list[Unit]:
    """Load a profile's units (checked against the process table) and apply its arguments and environment."""
    units = load_units(units_dir, profile.units)
    check_processes(units)
    names = {u.name for u in units}
    for name in list(profile.unit_args) + list(profile.unit_env):
        if name not in names:
            raise ValueError(f"profile {profile.name}: overrides for {name}, which the profile does not start")
    out = []
    for unit in units:
        env = dict(profile.env)
        env.update(profile.unit_env.get(unit.name, {}))
        out.append(unit.with_overrides(profile.unit_args.get(unit.name, ()), env))
    return out
