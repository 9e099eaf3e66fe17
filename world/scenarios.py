"""The scenario catalogue: name -> a seeded highway-env road with traffic, and the ego's route choice.

Each scenario is built from one highway-env environment class (instantiated directly, never through
`gym.make`, so no wrappers and no rendering), reset with the episode seed so all traffic randomness comes
from `env.np_random`. Where a junction allows it the route choice (which exit, left / straight / right) is
drawn from the seed by a separate generator, so the same seed always gives the same route and traffic.

Pitfall handled here: `IntersectionEnv._make_vehicles` writes DISTANCE_WANTED / COMFORT_ACC_* onto the
class named by `other_vehicles_type`. We point that config at a private subclass so the leak stays in it,
and we snapshot/restore the IDMVehicle class attributes around every build as a second guard.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from world.splits import SCENARIOS

SIM_HZ = 10


class IntersectionTrafficVehicle(IDMVehicle):
    """IDM traffic for the intersection; absorbs the env's class-attribute writes so IDMVehicle stays clean."""


_IDM_ATTRS = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "TIME_WANTED", "DELTA", "ACC_MAX")


@dataclass(frozen=True)
class RouteChoice:
    """One way of driving a scenario: where the ego starts and which node it heads for."""

    name: str
    destination: str | None = None  # highway-env node to reach; None = keep following the road
    start_lane: LaneIndex | None = None  # None = where the env put its ego
    start_s: float = 0.0
    start_speed: float | None = None


@dataclass(frozen=True)
class ScenarioSpec:
    name: str
    env_class: str  # attribute of highway_env.envs
    routes: tuple[RouteChoice, ...]
    config: Callable[[float], dict] = field(repr=False)  # density -> env config overrides
    loop: bool = False  # the road is a closed loop (racetrack): the route repeats


def _highway(d: float) -> dict:
    return {"lanes_count": 3, "vehicles_count": max(0, round(20 * d)), "vehicles_density": max(0.2, d)}


def _exit(d: float) -> dict:
    return {"lanes_count": 3, "vehicles_count": max(0, round(12 * d)), "vehicles_density": max(0.2, d)}


def _intersection(d: float) -> dict:
    return {
        "initial_vehicle_count": max(1, round(10 * d)),
        "spawn_probability": float(np.clip(0.6 * d, 0.0, 1.0)),
        "other_vehicles_type": f"{__name__}.IntersectionTrafficVehicle",
        "destination": "o2",
    }


def _racetrack(d: float) -> dict:
    return {"other_vehicles": max(0, round(4 * d))}


def _none(d: float) -> dict:
    return {}


CATALOGUE: dict[str, ScenarioSpec] = {
    "highway": ScenarioSpec("highway", "HighwayEnvFast", (RouteChoice("straight"),), _highway),
    "merge": ScenarioSpec(
        "merge",
        "MergeEnv",
        (
            RouteChoice("main", destination="d"),
            RouteChoice("ramp", destination="d", start_lane=("j", "k", 0), start_s=40.0, start_speed=22.0),
        ),
        _none,
    ),
    "exit": ScenarioSpec(
        "exit", "ExitEnv", (RouteChoice("exit", destination="exit"), RouteChoice("straight", destination="3")), _exit
    ),
    "roundabout": ScenarioSpec(
        "roundabout",
        "RoundaboutEnv",
        (RouteChoice("right", "exr"), RouteChoice("straight", "nxr"), RouteChoice("left", "wxr")),
        _none,
    ),
    "intersection": ScenarioSpec(
        "intersection",
        "IntersectionEnv",
        (RouteChoice("left", "o1"), RouteChoice("straight", "o2"), RouteChoice("right", "o3")),
        _intersection,
    ),
    "racetrack": ScenarioSpec("racetrack", "RacetrackEnv", (RouteChoice("loop"),), _racetrack, loop=True),
    "u-turn": ScenarioSpec("u-turn", "UTurnEnv", (RouteChoice("u-turn", destination="d"),), _none),
    "two-way": ScenarioSpec("two-way", "TwoWayEnv", (RouteChoice("straight"),), _none),
}
assert tuple(CATALOGUE) == SCENARIOS, "world/splits.py SCENARIOS and the catalogue must list the same names"


def get_spec(name: str) -> ScenarioSpec:
    if name not in CATALOGUE:
        raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")
    return CATALOGUE[name]


def route_choice(name: str, seed: int) -> RouteChoice:
    """The route for (scenario, seed), drawn by its own generator so it never shifts the traffic draws."""
    spec = get_spec(name)
    rng = np.random.default_rng([int(seed), 0x5EED])
    return spec.routes[int(rng.integers(len(spec.routes)))]


@dataclass
class BuiltScenario:
    """A reset highway-env env whose ego is still the env's own vehicle (the sim swaps in the expert)."""

    name: str
    seed: int
    density: float
    env: AbstractEnv
    road: Road
    ego: Vehicle
    choice: RouteChoice
    route: list[LaneIndex]  # lane-level route from the ego's start lane (ids resolved by continuity)
    tick_hook: Callable[[], None] | None  # scenario traffic upkeep per 10 Hz tick (spawn / clear)


def _env_config(spec: ScenarioSpec, density: float) -> dict:
    cfg = {
        "simulation_frequency": SIM_HZ,
        "policy_frequency": SIM_HZ,
        "duration": 10_000,
        "offscreen_rendering": True,
        "observation": {"type": "Kinematics"},
    }
    cfg.update(spec.config(density))
    return cfg


def build_scenario(name: str, seed: int, density: float = 1.0) -> BuiltScenario:
    """Build and reset the env for (scenario, seed, density); deterministic for equal arguments."""
    import highway_env.envs as henvs

    spec = get_spec(name)
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if not np.isfinite(density) or density < 0 or density > 4:
        raise ValueError(f"density must be in [0, 4], got {density!r}")
    saved = {a: getattr(IDMVehicle, a) for a in _IDM_ATTRS}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = getattr(henvs, spec.env_class)(config=_env_config(spec, density), render_mode=None)
            env.reset(seed=int(seed))
    finally:
        for attr, value in saved.items():
            setattr(IDMVehicle, attr, value)
    if name == "roundabout":
        _regulate_roundabout(env)
    road = env.road
    choice = route_choice(name, int(seed))
    ego = env.vehicle
    if choice.start_lane is not None:
        lane = road.network.get_lane(choice.start_lane)
        ego.position = lane.position(choice.start_s, 0.0)
        ego.heading = lane.heading_at(choice.start_s)
        if choice.start_speed is not None:
            ego.speed = choice.start_speed
        ego.on_state_update()
        _clear_around(road, ego, radius=20.0)
    _apply_density(spec, road, ego, density, env.np_random)
    start_lane = road.network.get_closest_lane_index(ego.position, ego.heading)
    route = resolve_route(road.network, start_lane, choice.destination, loop=spec.loop)
    hook = _intersection_hook(env) if name == "intersection" else None
    return BuiltScenario(name, int(seed), float(density), env, road, ego, choice, route, hook)


class RoundaboutRoad(RegulatedRoad):
    """RegulatedRoad whose conflict test survives highway-env's route prediction bug.

    `predict_trajectory_constant_speed` keeps the current lane id on the next road of the route, which
    raises IndexError where that road has fewer lanes (inner ring lane -> single-lane exit); such a pair is
    treated as "no conflict this regulation tick".
    """

    @staticmethod
    def is_conflict_possible(v1: Vehicle, v2: Vehicle, horizon: int = 3, step: float = 0.25) -> bool:
        try:
            return bool(RegulatedRoad.is_conflict_possible(v1, v2, horizon, step))
        except (IndexError, KeyError):
            return False


def _regulate_roundabout(env: AbstractEnv) -> None:
    """Move the roundabout onto a RegulatedRoad: ring lanes (circular) have priority over the entries.

    highway-env builds it on a plain Road, so traffic entering the ring never gives way. Same network,
    vehicles, objects and random generator; every vehicle's `road` is repointed.
    """
    from highway_env.road.lane import CircularLane

    old = env.road
    for tos in old.network.graph.values():
        for lanes in tos.values():
            for lane in lanes:
                lane.priority = 1 if isinstance(lane, CircularLane) else 0
    road = RoundaboutRoad(network=old.network, vehicles=old.vehicles, obstacles=old.objects,
                         np_random=old.np_random, record_history=old.record_history)
    for thing in [*road.vehicles, *road.objects]:
        thing.road = road
    env.road = road


def _clear_around(road: Road, ego: Vehicle, radius: float) -> None:
    """Remove traffic that would overlap (or nearly) the ego's start; avoids a crash at t = 0."""
    road.vehicles = [
        v for v in road.vehicles if v is ego or np.linalg.norm(v.position - ego.position) >= radius
    ]


def _apply_density(spec: ScenarioSpec, road: Road, ego: Vehicle, density: float, rng: np.random.Generator) -> None:
    """Scenarios without a traffic-count knob: thin the traffic (density < 1) or add vehicles (> 1)."""
    if spec.config(1.0):
        return  # the env's own config already scales traffic
    others = [v for v in road.vehicles if v is not ego]
    if density < 1.0:
        keep = rng.uniform(size=len(others)) < density
        road.vehicles = [ego] + [v for v, k in zip(others, keep, strict=True) if k]
        return
    extra = round((density - 1.0) * max(1, len(others)))
    lanes = [(f, t, i) for f, tos in road.network.graph.items() for t, ls in tos.items() for i in range(len(ls))]
    tries = 0
    while extra > 0 and tries < 50:
        tries += 1
        index = lanes[int(rng.integers(len(lanes)))]
        lane = road.network.get_lane(index)
        s = float(rng.uniform(0, lane.length))
        pos = lane.position(s, 0.0)
        if any(np.linalg.norm(v.position - pos) < 25.0 for v in road.vehicles):
            continue
        speed = float(lane.speed_limit or 20.0) * float(rng.uniform(0.6, 0.8))
        v = IDMVehicle(road, pos, lane.heading_at(s), speed)
        v.plan_route_to(_any_sink(road.network, index[1]))
        road.vehicles.append(v)
        extra -= 1


def _any_sink(net: RoadNetwork, node: str) -> str:
    """A node reachable from `node` with no outgoing roads (or `node` itself on loops)."""
    seen, frontier = {node}, [node]
    while frontier:
        cur = frontier.pop(0)
        nxt = sorted(net.graph.get(cur, {}))
        if not nxt:
            return cur
        for n in nxt:
            if n not in seen:
                seen.add(n)
                frontier.append(n)
    return node


def _intersection_hook(env: AbstractEnv) -> Callable[[], None]:
    """The intersection spawns/clears traffic inside env.step; a manual tick loop must do it itself."""
    p = float(env.config["spawn_probability"])

    def hook() -> None:
        env._clear_vehicles()
        env._spawn_vehicle(spawn_probability=p)

    return hook


def resolve_route(net: RoadNetwork, start: LaneIndex, destination: str | None, loop: bool = False,
                  min_length_m: float = 1500.0) -> list[LaneIndex]:
    """Lane-level route from `start`: roads of the shortest path (or the loop), lane ids by continuity."""
    if destination is not None:
        nodes = net.shortest_path(start[1], destination)
        if not nodes or nodes[-1] != destination:
            raise ValueError(f"no road from {start} to {destination!r}")
        roads = [(nodes[i], nodes[i + 1]) for i in range(len(nodes) - 1)]
    else:
        roads = []
        if loop:
            node, length = start[1], net.get_lane(start).length
            while length < min_length_m:
                nxt = sorted(net.graph.get(node, {}))
                if not nxt:
                    break
                lane = net.graph[node][nxt[0]][0]
                roads.append((node, nxt[0]))
                length += lane.length
                node = nxt[0]
    route = [start]
    for _from, _to in roads:
        prev = net.get_lane(route[-1])
        end = prev.position(prev.length, 0.0)
        lanes = net.graph[_from][_to]
        dists = [np.linalg.norm(lane.position(0.0, 0.0) - end) for lane in lanes]
        route.append((_from, _to, int(np.argmin(dists))))
    return route


def good_lanes(net: RoadNetwork, route: list[LaneIndex], successors: dict[LaneIndex, list[LaneIndex]]
               ) -> dict[tuple[str, str], set[int]]:
    """Per route road, the lane ids from which the rest of the route can be driven without a late change.

    Worked backwards: on the last road every lane is good; on an earlier road a lane is good if one of its
    successors is good; if none is, the lanes laterally nearest to the good ones (the expert moves over early).
    """
    roads = [r[:2] for r in route]
    result: dict[tuple[str, str], set[int]] = {}
    next_good: set[LaneIndex] | None = None
    for _from, _to in reversed(roads):
        ids = range(len(net.graph[_from][_to]))
        if next_good is None:
            good = set(ids)
        else:
            good = {i for i in ids if any(s in next_good for s in successors.get((_from, _to, i), []))}
            if not good:
                targets = [net.get_lane(g).position(0.0, 0.0) for g in next_good]
                dist = {
                    i: min(np.linalg.norm(net.get_lane((_from, _to, i)).position(
                        net.get_lane((_from, _to, i)).length, 0.0) - t) for t in targets)
                    for i in ids
                }
                best = min(dist.values())
                good = {i for i, d in dist.items() if d <= best + 0.5}
        result[(_from, _to)] = good
        next_good = {(_from, _to, i) for i in good}
    return result
