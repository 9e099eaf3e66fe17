"""The one table of topics (DESIGN section 3): key expression suffix -> message type, rate, recorded.

Nothing else in the project spells a key expression; use `key(ns, topic)` / `stats_key(ns, node)`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from schemas.messages import Episode, Guidance, Message, ModuleStats, Plan, SensorFrame, Truth

ROOT = "mimir"
DEFAULT_NAMESPACE = "default"
NODES = ("world", "slow_guidance", "fast_planner", "recorder")


@dataclass(frozen=True)
class Topic:
    name: str  # suffix under mimir/<ns>/
    message: type[Message]
    rate_hz: float | None  # expected rate (None = per event)
    recorded: bool
    publishers: tuple[str, ...]
    doc: str


SERVICE_TABLE: dict[str, Topic] = {
    t.name: t
    for t in (
        Topic("sensors/frame", SensorFrame, 2.0, True, ("world",), "sensor frame: world -> guidance, planner"),
        Topic("guidance", Guidance, 1.0, True, ("slow_guidance",), "goal + Laplace scale, every k-th frame"),
        Topic("plan", Plan, 2.0, True, ("fast_planner",), "4 s trajectory, every frame"),
        Topic("truth", Truth, 2.0, True, ("world",), "scene ground truth for recording/scoring"),
        Topic("stats/*", ModuleStats, 1.0, True, NODES, "per-node FPS/latency/drops, 1 Hz"),
        Topic("episode", Episode, None, True, ("world",), "episode start/end with scores"),
    )
}


def validate_namespace(ns: str) -> str:
    if not ns or not all(c.isalnum() or c in "-_" for c in ns):
        raise ValueError(f"namespace {ns!r} must be non-empty letters, digits, '-' or '_'")
    return ns


def key(ns: str, topic: str) -> str:
    """Key expression of a topic of the table, e.g. key('default', 'plan') -> 'mimir/default/plan'."""
    if topic not in SERVICE_TABLE:
        raise KeyError(f"topic {topic!r} is not in the service table")
    return f"{ROOT}/{validate_namespace(ns)}/{topic}"


def stats_key(ns: str, node: str) -> str:
    return f"{ROOT}/{validate_namespace(ns)}/stats/{node}"


def alive_key(ns: str, node: str) -> str:
    return f"{ROOT}/{validate_namespace(ns)}/alive/{node}"


def all_key(ns: str) -> str:
    return f"{ROOT}/{validate_namespace(ns)}/**"


def topic_of_key(ns: str, key_expr: str) -> Topic | None:
    """Which table entry a received key expression belongs to (stats/<node> -> 'stats/*')."""
    prefix = f"{ROOT}/{ns}/"
    if not key_expr.startswith(prefix):
        return None
    suffix = key_expr[len(prefix) :]
    if suffix.startswith("stats/"):
        return SERVICE_TABLE["stats/*"]
    return SERVICE_TABLE.get(suffix)


def json_schema(message: type[Message]) -> dict[str, Any]:
    """JSON schema of a message (for MCAP channels with schema encoding `jsonschema`)."""
    schema = message.model_json_schema(by_alias=True, mode="serialization")
    schema["title"] = message.SCHEMA
    return schema
