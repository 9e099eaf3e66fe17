"""Security (issue "Reliability and security", item 4).

- The default launch profiles (sim, vehicle) under the Supervisor, stand-in models: no process binds or talks
  to a non-loopback address and none opens a UDP socket (no multicast scouting).
- deploy/zenoh/router.json5 opened as a Python zenoh router on a free loopback port with a temporary usrpwd
  dictionary: an authenticated fast_planner may publish plan; a client with a wrong password or without
  credentials cannot even connect, and an authenticated node that is not the planner (or not guidance) cannot
  publish plan (or inject guidance): neither a subscriber in the router nor an authorised client receives it.
- The documented peer configs deploy/zenoh/peer-*.json5 agree with runtime.transport.LocalNetwork.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from runtime.profiles import resolve_profile, units_for_profile
from runtime.supervisor import Supervisor
from runtime.transport import NODE_INDEX, LocalNetwork
from runtime.units import DEFAULT_UNITS_DIR
from tests.conftest import json5_load
from tests.procs import alive, free_base_port, inet_sockets, non_loopback

ZENOH_DIR = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
STANDIN_ARGS = {
    "mimir-slow-guidance.service": ["--model-factory", "mimir.standins:make_guidance"],
    "mimir-fast-planner.service": ["--model-factory", "mimir.standins:make_planner"],
    "mimir-recorder.service": ["--no-viz"],
    "mimir-world.service": ["--episodes", "1", "--duration", "3", "--no-score", "--linger", "--rate", "4"],
}


@pytest.mark.parametrize("profile_name", ["vehicle", pytest.param("sim", marks=pytest.mark.slow)])
def test_default_profiles_stay_on_loopback(tmp_path: Path, profile_name: str) -> None:
    port = free_base_port()
    shipped = resolve_profile(profile_name)
    units = units_for_profile(shipped, DEFAULT_UNITS_DIR)
    names = [u.name for u in units if u.kind == "service"]
    lines = [f"units = {json.dumps(list(shipped.units))}", "[env]", f'MIMIR_ZENOH_BASE_PORT = "{port}"']
    lines += [f'{k} = "{v}"' for k, v in shipped.env.items()]
    for name in names:
        args = list(shipped.unit_args.get(name, ())) + STANDIN_ARGS.get(name, []) + ["--log-level", "WARNING"]
        lines += [f'[unit."{name}"]', f"args = {json.dumps(args)}"]
    (tmp_path / "p.toml").write_text("\n".join(lines) + "\n")
    units = units_for_profile(resolve_profile(str(tmp_path / "p.toml")), DEFAULT_UNITS_DIR)
    sockets: list[tuple[str, str, str, str]] = []
    with Supervisor(units, tmp_path / "run") as sup:
        assert sup.start(timeout=180), "\n".join(sup.status_lines())
        started = {e.pid for e in sup.events(kind="start") if e.pid}
        for _ in range(8):  # sample while the stack talks (the sim world drives frames; the mesh is connected)
            for pid in sup.pids().values():
                sockets.extend(inet_sockets(pid))
            time.sleep(0.5)
        assert all(s.active_state == "active" for s in sup.status()), sup.status_lines()
        assert sup.stop(timeout=60)
    assert not [pid for pid in started if alive(pid)]
    assert sockets, "sockets were sampled"
    listening = {s for s in sockets if s[3] == "0A"}  # TCP LISTEN
    assert listening, sockets
    assert non_loopback(sockets) == [], "no socket on a non-loopback address, no UDP"
    ports = {int(local.rsplit(":", 1)[1]) for _proto, local, _remote, state in listening}
    assert ports <= set(range(port, port + len(NODE_INDEX))), ports


def test_peer_config_files_match_the_code() -> None:
    """deploy/zenoh/peer-*.json5 (documentation) say what LocalNetwork builds; zenoh accepts them."""
    net = LocalNetwork()
    for node in NODE_INDEX:
        doc = json5_load(ZENOH_DIR / f"peer-{node}.json5")
        cfg = net.config(node)
        assert doc["mode"] == "peer"
        assert doc["scouting"]["multicast"]["enabled"] is False and doc["scouting"]["gossip"]["enabled"] is False
        for k in ("listen/endpoints", "connect/endpoints", "transport/link/tx/lease",
                  "transport/link/tx/queue/congestion_control/drop/wait_before_drop"):
            a, b = k.split("/", 1)
            got = doc[a]
            for part in b.split("/"):
                got = got[part]
            assert got == json.loads(cfg.get_json(k)), (node, k)


# --- the router with authentication and access control -------------------------------------------------------

PASSWORDS = {"world": "pw-world-1", "slow_guidance": "pw-guidance-2", "fast_planner": "pw-planner-3",
             "recorder": "pw-recorder-4"}


def client_config(port: int, user: str | None, password: str | None) -> zenoh.Config:
    text = (ZENOH_DIR / "client-fast_planner.json5").read_text().replace("ROUTER_ADDRESS", f"127.0.0.1:{port}")
    if user is None:
        text = text.replace('auth: { usrpwd: { user: "fast_planner", password: "PASSWORD" } }', "")
    else:
        text = text.replace('user: "fast_planner"', f'user: "{user}"').replace("PASSWORD", password or "")
    cfg = zenoh.Config.from_json5(text)
    cfg.insert_json5("connect/timeout_ms", "3000")
    return cfg


@pytest.fixture
def router(tmp_path: Path) -> Iterator[tuple[int, list[tuple[str, bytes]]]]:
    port = free_base_port(1)
    dictionary = tmp_path / "usrpwd.txt"
    dictionary.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    dictionary.chmod(0o600)
    text = (ZENOH_DIR / "router.json5").read_text()
    text = text.replace("ROUTER_ADDRESS", f"127.0.0.1:{port}").replace("DICTIONARY_FILE", str(dictionary))
    session = zenoh.open(zenoh.Config.from_json5(text))
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(s: zenoh.Sample) -> None:
        with lock:
            got.append((str(s.key_expr), s.payload.to_bytes()))

    sub = session.declare_subscriber("mimir/**", on_sample)
    try:
        yield port, got
    finally:
        sub.undeclare()
        session.close()


def test_router_config_sets_auth_and_acl() -> None:
    doc = json5_load(ZENOH_DIR / "router.json5")
    assert doc["mode"] == "router"
    assert doc["scouting"]["multicast"]["enabled"] is False and doc["scouting"]["gossip"]["enabled"] is False
    acl = doc["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    by_rule: dict[str, set[str]] = {}
    for policy in acl["policies"]:
        for rule in policy["rules"]:
            for subj in policy["subjects"]:
                by_rule.setdefault(rule, set()).update(subjects[subj]["usernames"])
    plan_rules = [i for i, r in rules.items() if "put" in r["messages"] and "ingress" in r["flows"]
                  and any(k.endswith("/plan") for k in r["key_exprs"])]
    guid_rules = [i for i, r in rules.items() if "put" in r["messages"] and "ingress" in r["flows"]
                  and any(k.endswith("/guidance") for k in r["key_exprs"])]
    assert {u for i in plan_rules for u in by_rule.get(i, ())} == {"fast_planner"}
    assert {u for i in guid_rules for u in by_rule.get(i, ())} == {"slow_guidance"}


def _kp(s: zenoh.Sample) -> tuple[str, bytes]:
    return str(s.key_expr), s.payload.to_bytes()


def test_router_auth_and_acl_on_loopback(router: tuple[int, list[tuple[str, bytes]]]) -> None:
    port, at_router = router
    # Wrong password, unknown user, no credentials: the router refuses the session itself.
    for user, password in [("fast_planner", "wrong"), ("intruder", "x"), (None, None)]:
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config(port, user, password))
    world = zenoh.open(client_config(port, "world", PASSWORDS["world"]))
    planner = zenoh.open(client_config(port, "fast_planner", PASSWORDS["fast_planner"]))
    guidance = zenoh.open(client_config(port, "slow_guidance", PASSWORDS["slow_guidance"]))
    at_planner: list[tuple[str, bytes]] = []
    at_world: list[tuple[str, bytes]] = []
    try:
        s1 = planner.declare_subscriber("mimir/**", lambda s: at_planner.append(_kp(s)))
        s2 = world.declare_subscriber("mimir/**", lambda s: at_world.append(_kp(s)))
        time.sleep(0.5)
        planner.put("mimir/default/plan", b"planner-plan")  # allowed
        guidance.put("mimir/default/guidance", b"guidance-guidance")  # allowed
        world.put("mimir/default/sensors/frame", b"world-frame")  # allowed
        world.put("mimir/default/plan", b"world-plan")  # denied: only the planner publishes plan
        guidance.put("mimir/default/plan", b"guidance-plan")  # denied
        world.put("mimir/default/guidance", b"world-guidance")  # denied: injected guidance
        planner.put("mimir/default/guidance", b"planner-guidance")  # denied
        planner.put("mimir/default/sensors/frame", b"planner-frame")  # denied: only the world publishes frames
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not (
            {b"planner-plan", b"guidance-guidance", b"world-frame"} <= {p for _k, p in at_router}
            and any(p == b"guidance-guidance" for _k, p in at_planner)
            and any(p == b"planner-plan" for _k, p in at_world)
        ):
            time.sleep(0.05)
        time.sleep(0.5)  # anything denied that were to slip through would have arrived by now
        s1.undeclare()
        s2.undeclare()
    finally:
        for s in (world, planner, guidance):
            s.close()
    router_payloads = {p for _k, p in at_router}
    assert {b"planner-plan", b"guidance-guidance", b"world-frame"} <= router_payloads, at_router
    denied = {b"world-plan", b"guidance-plan", b"world-guidance", b"planner-guidance", b"planner-frame"}
    assert not denied & router_payloads, at_router
    # Other clients never receive a denied publication (a session's own subscriber sees its own puts locally).
    assert not {b"world-plan", b"world-guidance", b"guidance-plan"} & {p for _k, p in at_planner}, at_planner
    assert not {b"guidance-plan", b"planner-guidance", b"planner-frame"} & {p for _k, p in at_world}, at_world
    assert ("mimir/default/guidance", b"guidance-guidance") in at_planner
    assert ("mimir/default/plan", b"planner-plan") in at_world
