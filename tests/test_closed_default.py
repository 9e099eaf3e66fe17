"""Closed by default (issue 16, deliverable 1).

- The shipped units put the stack on unix sockets in their RuntimeDirectory (mode 0700); a launched stack
  (vehicle units, stand-in models, no explicit port) has no TCP or UDP socket at all.
- A client dropped to uid/gid 65534 (nobody) in a child process can neither connect to those sockets nor get
  a single message to the stack; the same child without the drop can (so the check can fail).
- TLS example: deploy/zenoh/router-tls.json5 + client-tls.json5 merged into the router/client configs, with a
  self-signed CA and router certificate made here: the authenticated planner publishes over TLS, the ACL
  still holds, and a client that does not trust the CA cannot connect.
"""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from runtime.profiles import resolve_profile, units_for_profile
from runtime.supervisor import Supervisor
from runtime.transport import BASE_PORT_ENV, UNIX_DIR_ENV, LocalNetwork, unix_dir_in
from runtime.units import DEFAULT_UNITS_DIR, load_unit
from schemas.arrays import MessageError
from schemas.codec import decode
from schemas.messages import ModuleStats
from tests.procs import alive, free_base_port, inet_sockets
from tests.test_security import PASSWORDS, STANDIN_ARGS, ZENOH_DIR, client_config

ROOT = Path(__file__).resolve().parents[1]
STACK = ("mimir-recorder.service", "mimir-slow-guidance.service", "mimir-fast-planner.service")
NOBODY = 65534


def test_units_declare_a_private_runtime_directory() -> None:
    for name in (*STACK, "mimir-world.service"):
        unit = load_unit(DEFAULT_UNITS_DIR, name)
        env = dict(unit.environment)
        assert unit.runtime_directory == ("mimir",) and unit.runtime_directory_mode == 0o700, name
        assert env[UNIX_DIR_ENV] == "%t/mimir" and BASE_PORT_ENV not in env, name


def test_explicit_port_wins_over_the_unix_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(UNIX_DIR_ENV, "/tmp/x")
    monkeypatch.delenv(BASE_PORT_ENV, raising=False)
    assert LocalNetwork.from_env().endpoint("world") == "unixsock-stream//tmp/x/world.sock"
    monkeypatch.setenv(BASE_PORT_ENV, "23000")
    assert LocalNetwork.from_env().endpoint("world") == "tcp/127.0.0.1:23000"
    with pytest.raises(ValueError, match="longer than 107 bytes"):
        LocalNetwork(unix_dir="/tmp/" + "d" * 120).endpoint("world")


@pytest.fixture(scope="module")
def unix_stack() -> Iterator[tuple[Supervisor, str]]:
    """The vehicle units with stand-ins and the shipped defaults (no port)."""
    tmp = Path(tempfile.mkdtemp(prefix="mimir-closed-default-a-long-directory-name-", dir="/tmp"))
    lines = [f"units = {json.dumps(list(STACK))}", "[env]", 'OMP_NUM_THREADS = "1"']
    for name in STACK:
        lines += [f'[unit."{name}"]', f"args = {json.dumps(STANDIN_ARGS[name] + ['--log-level', 'WARNING'])}"]
    (tmp / "p.toml").write_text("\n".join(lines) + "\n")
    units = units_for_profile(resolve_profile(str(tmp / "p.toml")), DEFAULT_UNITS_DIR)
    env_port = os.environ.pop(BASE_PORT_ENV, None)
    sup = Supervisor(units, tmp / "run")
    try:
        assert sup.start(timeout=180), "\n".join(sup.status_lines())
        yield sup, unix_dir_in(sup.runtime_root)
    finally:
        started = {e.pid for e in sup.events(kind="start") if e.pid}
        sup.close(timeout=30)
        if env_port is not None:
            os.environ[BASE_PORT_ENV] = env_port
        assert not [pid for pid in started if alive(pid)]
        shutil.rmtree(tmp, ignore_errors=True)


def _stats_from(network: LocalNetwork, seconds: float) -> set[str]:
    """Which nodes' stats a tool session (this user) hears within `seconds`."""
    seen: set[str] = set()
    with zenoh.open(network.config(None)) as session:
        sub = session.declare_subscriber("mimir/default/stats/*", lambda s: seen.add(str(s.key_expr).rsplit("/")[-1]))
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and len(seen) < 3:
            time.sleep(0.1)
        sub.undeclare()
    return seen


def test_default_launch_has_no_ip_socket_and_a_0700_socket_dir(unix_stack: tuple[Supervisor, str]) -> None:
    sup, unix_dir = unix_stack
    sockets = []
    for _ in range(6):
        for pid in sup.pids().values():
            sockets.extend(inet_sockets(pid))
        time.sleep(0.5)
    assert sockets == [], f"a default stack must have no TCP/UDP socket: {sockets}"
    mode = stat.S_IMODE(os.stat(unix_dir).st_mode)
    assert mode == 0o700, oct(mode)
    socks = sorted(p.name for p in Path(unix_dir).iterdir() if stat.S_ISSOCK(p.stat().st_mode))
    assert socks == ["fast_planner.sock", "recorder.sock", "slow_guidance.sock"], socks
    assert _stats_from(LocalNetwork(unix_dir=unix_dir), 20) >= {"fast_planner", "slow_guidance"}


INTRUDER = r"""
import json, os, socket, sys, time
import zenoh
from runtime.transport import LocalNetwork
unix_dir, drop = sys.argv[1], sys.argv[2] == "drop"
if drop:  # everything is imported: from here on this process is user nobody, with no supplementary groups
    os.setgroups([])
    os.setgid(65534)
    os.setuid(65534)
net = LocalNetwork(unix_dir=unix_dir)
errors = {}
for node in ("fast_planner", "slow_guidance", "recorder"):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.connect(net.endpoint(node).split("/", 1)[1])
        errors[node] = "connected"
    except OSError as exc:
        errors[node] = type(exc).__name__
    finally:
        s.close()
session = zenoh.open(net.config(None))
for i in range(40):
    session.put("mimir/default/plan", b"intruder-plan")
    session.put("mimir/default/guidance", b"intruder-guidance")
    time.sleep(0.05)
session.close()
print(json.dumps({"uid": os.getuid(), "connect": errors}))
"""


def _intrude(unix_dir: str, drop: bool) -> tuple[dict, int]:
    """Run the intruder child; returns its report and how many of its payloads the stack's nodes counted.

    Its payloads are not msgpack, so a node that receives one counts it in ModuleStats.rejected (the planner
    for guidance, the recorder for everything); the rise of those counters is what got through."""
    latest: dict[str, ModuleStats] = {}
    lock = threading.Lock()

    def on_stats(s: zenoh.Sample) -> None:
        with contextlib.suppress(MessageError):
            msg = decode(s.payload.to_bytes(), ModuleStats)
            with lock:
                latest[msg.node] = msg

    def rejected() -> int:
        with lock:
            return sum(sum(m.rejected.values()) for m in latest.values())

    with zenoh.open(LocalNetwork(unix_dir=unix_dir).config(None)) as session:
        sub = session.declare_subscriber("mimir/default/stats/*", on_stats)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not {"fast_planner", "recorder"} <= set(latest):
            time.sleep(0.1)
        before = rejected()
        out = subprocess.run([sys.executable, "-c", INTRUDER, unix_dir, "drop" if drop else "keep"], cwd=ROOT,
                             capture_output=True, text=True, timeout=90,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
        time.sleep(2.5)  # two stats periods
        after = rejected()
        sub.undeclare()
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1]), after - before


@pytest.mark.skipif(os.geteuid() != 0, reason="dropping to another uid needs root")
def test_another_user_can_neither_connect_nor_publish(unix_stack: tuple[Supervisor, str]) -> None:
    _sup, unix_dir = unix_stack
    report, received = _intrude(unix_dir, drop=True)
    assert report["uid"] == NOBODY
    assert set(report["connect"].values()) == {"PermissionError"}, report
    assert received == 0
    # the control: the same client as the owning user gets through, so the check above can fail
    report, received = _intrude(unix_dir, drop=False)
    assert set(report["connect"].values()) == {"connected"} and received > 0, (report, received)


# --- TLS on loopback with a certificate made here ------------------------------------------------------------


def _certificates(directory: Path) -> None:
    """A self-signed CA, a router certificate for localhost/127.0.0.1 it signs, and an unrelated CA."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.timezone.utc)

    def build(subject: str, issuer: x509.Name | None, key, signer, ca: bool) -> x509.Certificate:  # noqa: ANN001
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)])
        b = (x509.CertificateBuilder().subject_name(name).issuer_name(issuer or name).public_key(key.public_key())
             .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
             .not_valid_after(now + datetime.timedelta(hours=2))
             .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        if not ca:
            b = b.add_extension(x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
        return b.sign(signer, hashes.SHA256())

    def pem(obj) -> bytes:  # noqa: ANN001
        if isinstance(obj, x509.Certificate):
            return obj.public_bytes(serialization.Encoding.PEM)
        return obj.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    ca_key, router_key, other_key = (ec.generate_private_key(ec.SECP256R1()) for _ in range(3))
    ca = build("mimir test CA", None, ca_key, ca_key, True)
    router = build("localhost", ca.subject, router_key, ca_key, False)
    other = build("someone else's CA", None, other_key, other_key, True)
    (directory / "ca.pem").write_bytes(pem(ca))
    (directory / "router.pem").write_bytes(pem(router))
    (directory / "router.key").write_bytes(pem(router_key))
    (directory / "router.key").chmod(0o600)
    (directory / "other-ca.pem").write_bytes(pem(other))


def _merge(cfg: zenoh.Config, overlay_text: str, keys: tuple[str, ...]) -> zenoh.Config:
    overlay = zenoh.Config.from_json5(overlay_text)
    for key in keys:
        cfg.insert_json5(key, overlay.get_json(key))
    return cfg


def test_tls_router_example_on_loopback(tmp_path: Path) -> None:
    _certificates(tmp_path)
    port = free_base_port(1)
    dictionary = tmp_path / "usrpwd.txt"
    dictionary.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    dictionary.chmod(0o600)
    router_text = (ZENOH_DIR / "router.json5").read_text().replace("ROUTER_ADDRESS", f"127.0.0.1:{port}")
    router_cfg = zenoh.Config.from_json5(router_text.replace("DICTIONARY_FILE", str(dictionary)))
    overlay = (ZENOH_DIR / "router-tls.json5").read_text()
    overlay = overlay.replace("ROUTER_ADDRESS", f"127.0.0.1:{port}").replace("CERT_DIR", str(tmp_path))
    router_cfg = _merge(router_cfg, overlay, ("listen/endpoints", "transport/link/tls"))
    assert json.loads(router_cfg.get_json("listen/endpoints")) == [f"tls/127.0.0.1:{port}"]
    assert json.loads(router_cfg.get_json("access_control/enabled")) is True  # the ACL stays
    client_overlay = (ZENOH_DIR / "client-tls.json5").read_text().replace("ROUTER_NAME", "localhost")
    client_overlay = client_overlay.replace("ROUTER_PORT", str(port)).replace("CERT_DIR", str(tmp_path))

    def client(user: str, ca: str = "ca.pem") -> zenoh.Config:
        cfg = _merge(client_config(port, user, PASSWORDS[user]), client_overlay.replace("ca.pem", ca),
                     ("connect/endpoints", "transport/link/tls"))
        return cfg

    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()
    with zenoh.open(router_cfg) as router:
        sub = router.declare_subscriber("mimir/**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
        with zenoh.open(client("fast_planner")) as planner, zenoh.open(client("recorder")) as recorder:
            time.sleep(0.5)
            planner.put("mimir/default/plan", b"over-tls")
            recorder.put("mimir/default/plan", b"not-the-planner")
            time.sleep(1.0)
        with pytest.raises(zenoh.ZError):
            zenoh.open(client("fast_planner", ca="other-ca.pem"))  # does not trust the router's certificate
        with pytest.raises(zenoh.ZError):  # and plain TCP is not offered
            zenoh.open(client_config(port, "fast_planner", PASSWORDS["fast_planner"]))
        sub.undeclare()
    with lock:
        assert ("mimir/default/plan", b"over-tls") in got
        assert ("mimir/default/plan", b"not-the-planner") not in got
