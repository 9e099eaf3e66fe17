"""The recorder node: everything under mimir/<ns>/** into MCAP, plus Foxglove viz channels.

One MCAP channel per key expression, schema encoding `jsonschema` (from the pydantic model), message encoding
`msgpack`, log_time = receive time, publish_time = the message's `mono_ns`. Samples are queued by the zenoh
callback and written by one writer thread, so a slow disk never blocks zenoh's receive path; the queue is
bounded and overflow is counted, never silent.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import queue
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from runtime import foxglove, sdnotify
from runtime.live import DEFAULT_LIVE_PORT, LiveView, check_port, port_from_env
from runtime.node import Node
from runtime.recording import DiskFullError, McapRecorder
from runtime.service_base import add_common_arguments, network_from_args, serve, setup_process
from schemas.arrays import MessageError
from schemas.codec import unpack
from schemas.service_table import all_key, json_schema, prefix, topic_of_key

log = logging.getLogger("mimir.recorder")
QUEUE_LIMIT = 20000


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parent,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class Recorder:
    """Writes every sample of the namespace; `lanes_of(scenario, seed)` (optional) adds lanes to the viz."""

    def __init__(
        self,
        node: Node,
        out: str | Path,
        metadata: dict[str, Any] | None = None,
        *,
        chunk_size: int = 64 * 1024,
        split_bytes: int | None = None,
        split_seconds: float | None = None,
        viz: bool = True,
        wal: bool = True,
        live: LiveView | None = None,
    ) -> None:
        self.node = node
        self.failure: str | None = None  # set when the disk filled up: the recording stopped, the file is sealed
        out = Path(out)
        if out.suffix != ".mcap":  # a directory: <dir>/session.mcap
            try:
                out.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ValueError(f"cannot create recording directory {out}: {exc.strerror or exc}") from None
            if not os.access(out, os.W_OK | os.X_OK):
                raise ValueError(f"recording directory {out} is not writable")
            if any(out.glob("session*.mcap")):  # left by a killed predecessor (split or not): keep, start anew
                out = out / time.strftime(f"session-%Y%m%d-%H%M%S-{os.getpid()}.mcap")
        meta = {"commit": git_commit(), "namespace": node.namespace, **(metadata or {})}
        self.mcap = McapRecorder(
            out,
            meta,
            chunk_size=chunk_size,
            split_bytes=split_bytes,
            split_seconds=split_seconds,
            flush_interval_s=1.0,
            wal=wal,
        )
        self.viz = viz
        self._queue: queue.Queue[tuple[str, bytes, int] | None] = queue.Queue(maxsize=QUEUE_LIMIT)
        self._builder = foxglove.VizBuilder()
        self.live = live
        self._viz_prefix = prefix(node.namespace)
        self.written = 0
        self.queue_high = 0  # most messages ever waiting for the writer (ModuleStats.gauges["queue_high"])
        self._channels: set[str] = set()  # key expressions registered with self.mcap
        self.progress = sdnotify.Progress("writer")
        self._writer = threading.Thread(target=self._write_loop, name="recorder:writer", daemon=True)
        self._writer.start()
        self._sub = node.session.declare_subscriber(all_key(node.namespace), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.node.stats.frames_in += 1
        try:
            self._queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        except queue.Full:
            self.node.stats.frames_dropped += 1
            self.node.reject("queue_full", str(sample.key_expr))
            return
        depth = self._queue.qsize()
        if depth > self.queue_high:  # the backlog's high-water mark: how far the writer fell behind, and when
            self.queue_high = depth
            self.node.stats.set_gauges({"queue_high": depth})

    def healthy(self) -> bool:
        """The watchdog's question before each ping: did the writer loop move since the last one? (It turns at
        least once a second while the queue is empty, so an idle recorder is healthy and a stuck write is not.)"""
        return self.progress.moved()

    def _write_loop(self) -> None:
        while True:
            self.progress.beat()
            try:
                item = self._queue.get(timeout=1.0)
            except queue.Empty:
                continue
            if item is None:
                return
            key_expr, payload, log_ns = item
            try:
                self._write(key_expr, payload, log_ns)
            except DiskFullError as exc:  # the file is sealed; stop the node with one clear line
                self.node.stats.reject("disk_full")
                self._stop(str(exc))
            except Exception as exc:  # one bad message must not stop the recording
                self.node.stats.reject("write_error")
                log.exception("recorder: cannot write a message on %s", key_expr)
                if self.mcap.closed:  # a split could not open its next file: stop, to be restarted into a new series
                    self._stop(f"the recording could not go on after a file split: {exc}")

    def _stop(self, reason: str) -> None:
        """Stop the node once, with one line; the service exits non-zero with `failure` and its unit restarts it."""
        if self.failure is None:
            self.failure = reason
            log.error("recording stopped: %s", reason)
            self.node.shutdown.set()

    def _write(self, key_expr: str, payload: bytes, log_ns: int) -> None:
        topic = topic_of_key(self.node.namespace, key_expr)
        publish_ns = log_ns
        if topic is not None and not topic.recorded:  # the table says which topics a recording keeps
            return
        if key_expr not in self._channels:  # once per topic: pydantic builds a JSON schema in ~3 ms
            if topic is None:
                self.mcap.channel(key_expr, "mimir.Unknown", {"type": "object"})
            else:
                self.mcap.channel(key_expr, topic.message.SCHEMA, json_schema(topic.message))
            self._channels.add(key_expr)
        envelope: dict[str, Any] | None = None  # unpacked once: the publish time here, the viz channels below
        if topic is not None:
            try:
                envelope = unpack(payload)
                publish_ns = int(envelope["mono_ns"])
            except Exception:
                self.node.reject("unparsable_envelope", key_expr)
        self.mcap.write(key_expr, payload, log_time_ns=log_ns, publish_time_ns=max(0, publish_ns))
        self.written += 1
        self.node.stats.frame_processed()
        if self.viz and topic is not None:
            self._viz(key_expr, envelope if envelope is not None else payload)

    def _viz(self, key_expr: str, payload: bytes | dict[str, Any]) -> None:
        """Foxglove channels (runtime/foxglove.py) into the same file, and to the live view when it is on."""
        try:
            messages = self._builder.feed(key_expr[len(self._viz_prefix) :], payload)
        except (MessageError, ValueError) as exc:
            self.node.reject("viz_error", key_expr, str(exc))
            return
        for msg in messages:
            topic = self._viz_prefix + msg.topic
            log_ns = time.time_ns()
            self.mcap.raw_channel(topic, msg.schema_name, msg.schema_encoding, msg.schema_data, msg.message_encoding)
            self.mcap.write(topic, msg.data, log_time_ns=log_ns, publish_time_ns=time.monotonic_ns())
            if self.live is not None:
                try:
                    self.live.log(topic, msg, log_ns)
                except Exception as exc:  # a live-view failure must never stop the recording
                    self.node.reject("live_error", topic, str(exc))

    def close(self) -> dict[str, Any]:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()
        self._queue.put(None)
        self._writer.join(timeout=30)
        self.mcap.close()
        if self.live is not None:
            self.live.close()
        return self.mcap.counters()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--out", required=True, help="MCAP file or directory (directory -> session.mcap)")
    parser.add_argument("--metadata", default=None, help="JSON object stored in the 'mimir' metadata record")
    parser.add_argument("--split-mb", type=float, default=None, help="start a new file after this many MB")
    parser.add_argument("--split-s", type=float, default=None, help="start a new file after this many seconds (0: "
                        "one file, e.g. a short demo overriding the unit's 300)")
    parser.add_argument("--chunk-kb", type=int, default=64, help="MCAP chunk size (a kill loses <= one chunk)")
    parser.add_argument("--no-viz", action="store_true", help="skip the Foxglove visualisation channels")
    parser.add_argument(
        "--live-port",
        type=int,
        default=None,
        help="serve a Foxglove live view on ws://127.0.0.1:PORT (default: off, or $MIMIR_LIVE_PORT; "
        f"Foxglove's usual port is {DEFAULT_LIVE_PORT}; 0: any free port)",
    )
    parser.add_argument(
        "--no-wal",
        action="store_true",
        help="no write-ahead side file (a SIGKILL then loses the open chunk, up to ~1 s)",
    )


def run(args: argparse.Namespace) -> int:
    setup_process(args, "recorder")
    try:
        metadata = json.loads(args.metadata) if args.metadata else {}
    except json.JSONDecodeError as exc:
        raise ValueError(f"--metadata is not JSON: {exc}") from None
    if not isinstance(metadata, dict):
        raise ValueError("--metadata must be a JSON object")
    live_port = port_from_env() if args.live_port is None else check_port(args.live_port)
    if live_port is not None and args.no_viz:
        raise ValueError("--live-port needs the visualisation channels (drop --no-viz)")
    node = Node("recorder", args.namespace, network_from_args(args))
    live = None
    try:
        if live_port is not None:
            live = LiveView(live_port)
            log.warning("live view: open Foxglove and connect to %s", live.url)
        recorder = Recorder(
            node,
            args.out,
            metadata,
            chunk_size=args.chunk_kb * 1024,
            split_bytes=int(args.split_mb * 1e6) if args.split_mb else None,
            split_seconds=args.split_s or None,
            viz=not args.no_viz,
            wal=not args.no_wal,
            live=live,
        )
    except BaseException:
        if live is not None:
            live.close()
        node.close()  # an open zenoh session must not be left to the interpreter's finalizers
        raise
    try:
        serve(node, f"recording {all_key(args.namespace)} to {args.out}", recorder.healthy)
    finally:
        recorder.close()
    if recorder.failure:
        raise ValueError(f"recording stopped: {recorder.failure}")
    return 0
