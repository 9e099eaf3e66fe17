"""`mimir bench --only live`: the planner with the Foxglove live view off and on, interleaved, in one run.

Each round is a real `mimir demo` (realtime mode, the shipped checkpoint, one episode), alternately without and
with `--live-port`; with it, a WebSocket client (Foxglove's protocol) connects as soon as the server is up,
subscribes to every advertised channel and reads everything, as a viewer would. From each round's recording:
the planner's FPS (plans per wall-clock second over the episode, and 1000 / median per-frame work) and the e2e
latency p99 of its plans. The ratio on/off is what docs/performance.md reports.
"""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np

from runtime.recording import iter_messages
from schemas.codec import decode
from schemas.messages import Plan

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Viewer(threading.Thread):
    """A Foxglove WebSocket client that subscribes to everything and counts what it gets, until stopped."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True, name="bench-live-viewer")
        self.url = f"ws://127.0.0.1:{port}"
        self.stop = threading.Event()
        self.messages = 0
        self.bytes = 0
        self.channels = 0

    def run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        import websockets

        while not self.stop.is_set():
            try:
                async with websockets.connect(self.url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
                    await self._read(ws)
                return
            except OSError:
                await asyncio.sleep(0.2)  # the recorder has not started the server yet
            except websockets.exceptions.WebSocketException:
                return  # the stack stopped

    async def _read(self, ws: Any) -> None:
        subscribed: set[int] = set()
        while not self.stop.is_set():
            try:
                raw = await asyncio.wait_for(ws.recv(), 0.5)
            except asyncio.TimeoutError:
                continue
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg.get("op") == "advertise":
                    new = [c["id"] for c in msg["channels"] if c["id"] not in subscribed]
                    subscribed.update(new)
                    self.channels = len(subscribed)
                    subs = [{"id": cid, "channelId": cid} for cid in new]
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif raw[:1] == b"\x01":
                self.messages += 1
                self.bytes += len(raw)


def planner_numbers(session: Path) -> dict[str, float]:
    """Plans per second over the episode, median per-plan model latency and the e2e p99, from a recording."""
    recv_ns: list[int] = []
    e2e: list[float] = []
    model: list[float] = []
    for topic, log_ns, _pub, payload in iter_messages(session):
        if topic == "mimir/default/plan":
            p = decode(payload, Plan)
            recv_ns.append(log_ns)
            e2e.append(p.e2e_latency_ms)
            model.append(p.latency_ms)
    if len(recv_ns) < 3:
        raise ValueError(f"{session}: only {len(recv_ns)} plans recorded")
    span_s = (recv_ns[-1] - recv_ns[0]) / 1e9
    return {
        "plans": len(recv_ns),
        "fps": (len(recv_ns) - 1) / span_s,
        "capacity_fps": 1000.0 / float(np.median(model)),
        "e2e_p50_ms": float(np.percentile(e2e, 50)),
        "e2e_p99_ms": float(np.percentile(e2e, 99)),
    }


def one_round(out: Path, live: bool, rate: float, duration: float, scenario: str) -> dict[str, Any]:
    port = _free_port() if live else None
    cmd = [
        sys.executable,
        "-m",
        "runtime.cli",
        "demo",
        "--mode",
        "realtime",
        "--rate",
        str(rate),
        "--episodes",
        "1",
        "--duration",
        str(duration),
        "--scenarios",
        scenario,
        "--pictures",
        "0",
        "--out",
        str(out),
        "--tcp",
    ]
    viewer = None
    if port is not None:
        cmd += ["--live-port", str(port)]
        viewer = Viewer(port)
        viewer.start()
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    finally:
        if viewer is not None:
            viewer.stop.set()
            viewer.join(timeout=10)
    if proc.returncode != 0:
        raise ValueError(f"demo round failed: {(proc.stderr or proc.stdout).strip().splitlines()[-1:]}")
    (run_dir,) = [d for d in out.iterdir() if d.is_dir()]
    row: dict[str, Any] = {"live": live, **planner_numbers(run_dir / "session.mcap")}
    if viewer is not None:
        row.update(viewer_messages=viewer.messages, viewer_mb=viewer.bytes / 1e6, viewer_channels=viewer.channels)
    return row


def bench_live(
    rounds: int = 2, rate: float = 8.0, duration: float = 60.0, scenario: str = "highway", progress: Any = None
) -> dict[str, Any]:
    """`rounds` pairs, off/on interleaved (off first, then on, ...), one result row per round."""
    if rounds < 1 or rate <= 0 or duration <= 0:
        raise ValueError("live bench: rounds >= 1, rate > 0 and duration > 0 needed")
    rows = []
    with tempfile.TemporaryDirectory(prefix="mimir-bench-live-") as tmp:
        for i in range(rounds):
            for live in (False, True):
                if progress:
                    progress(f"live view {'on' if live else 'off'}, round {i + 1}/{rounds}")
                out = Path(tmp) / f"r{i}-{'on' if live else 'off'}"
                out.mkdir()
                rows.append(one_round(out, live, rate, duration, scenario))

    def mean(live: bool, key: str) -> float:
        return float(np.mean([r[key] for r in rows if r["live"] == live]))

    summary = {k: {"off": mean(False, k), "on": mean(True, k)} for k in ("fps", "capacity_fps", "e2e_p99_ms")}
    for v in summary.values():
        v["on_over_off"] = v["on"] / v["off"]
    return {"rate_hz": rate, "duration_s": duration, "scenario": scenario, "rounds": rows, "summary": summary}


if __name__ == "__main__":
    print(json.dumps(bench_live(progress=lambda t: print(t, file=sys.stderr, flush=True)), indent=2))
