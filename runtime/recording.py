"""MCAP recording (docs/reliability.md), kept free of zenoh; reading and recovery are runtime/recording_read.py.

The recorder node (runtime/recorder.py) feeds `McapRecorder`; everything here works on bytes and files so it
is unit-tested and benchmarked (mimir/bench/recording.py) without a running stack.

Crash safety: the mcap Writer is given a stream that writes straight to the file descriptor (no Python-side
buffer), so every finished chunk is in the kernel the moment the Writer emits it. A SIGKILL therefore loses
at most the open chunk (bounded by `chunk_size` bytes and, optionally, `flush_interval_s` seconds);
`recover` then rebuilds a valid, indexed file from everything up to the first broken record.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import re
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from runtime.wal import WalChannel, WalWriter, wal_path

MCAP_MAGIC = b"\x89MCAP0\r\n"
METADATA_NAME = "mimir"
FILE_METADATA_NAME = "mimir.file"
SCHEMA_ENCODING = "jsonschema"
# What the recorder writes: msgpack application topics; json and protobuf (Foxglove SDK) visualisation topics.
SCHEMA_ENCODINGS = frozenset({"jsonschema", "protobuf"})
MESSAGE_ENCODINGS = frozenset({"msgpack", "json", "protobuf"})
DEFAULT_FILE_NAME = "session.mcap"
_U64_MAX = 2**64 - 1
_U32_MAX = 2**32 - 1
_SPLIT_RE = re.compile(r"_(\d{3,})\.mcap$")
log = logging.getLogger("mimir.recorder")

__all__ = ["McapRecorder", "DiskFullError"]


DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
# What `seal_at` appends: DataEnd (opcode 0x0F, crc 0), Footer (opcode 0x02, no summary), the closing magic.
_SEAL = b"\x0f" + (4).to_bytes(8, "little") + bytes(4) + b"\x02" + (20).to_bytes(8, "little") + bytes(20) + MCAP_MAGIC


class DiskFullError(ValueError):
    """The disk (or the file-size limit) is full: the file was cut back to its last whole chunk and sealed."""


class _DirectFile:
    """A write-through file for the mcap Writer: each `write` is an `os.write`, so finished chunks are in the
    kernel at once and survive a SIGKILL of this process (not a power cut unless `fsync_chunks`)."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n
        return len(data)

    def tell(self) -> int:
        return self._pos

    def seal_at(self, pos: int) -> bool:
        """Cut the file back to `pos` (a record boundary) and end it with DataEnd + Footer + magic: a valid MCAP
        without a summary (readers scan it). False when even those 50 bytes do not fit."""
        try:
            os.ftruncate(self._fd, pos)
            os.lseek(self._fd, pos, os.SEEK_SET)
            self._pos = pos
            self.write(_SEAL)
            return True
        except OSError:
            return False

    def flush(self) -> None:
        """Nothing is buffered here; kept because the mcap Writer calls it."""

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def _stringify_metadata(metadata: dict[str, Any]) -> dict[str, str]:
    """MCAP metadata is str -> str; non-string values (config dicts, numbers) are stored as JSON."""
    if not isinstance(metadata, dict):
        raise ValueError(f"metadata must be a dict of str -> str, got {type(metadata).__name__}")
    out: dict[str, str] = {}
    for key, value in metadata.items():
        if not isinstance(key, str):
            raise ValueError(f"metadata keys must be strings, got {key!r}")
        out[key] = value if isinstance(value, str) else json.dumps(value, sort_keys=True, default=str)
    return out


def _check_u64(name: str, value: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= _U64_MAX:
        raise ValueError(f"{name} must be an integer in [0, 2^64), got {value!r}")
    return value


class McapRecorder:
    """Writes one recording session to MCAP: jsonschema schemas, msgpack (or json) channels, a "mimir"
    metadata record, small zstd chunks flushed to the kernel as they finish, optional size/duration split.

    With a split limit the files are `<stem>_000.mcap`, `<stem>_001.mcap`, ...; each one is self-contained
    (header, every schema and channel known so far, the metadata). Channel ids are stable across the set.
    Thread-safe: zenoh callbacks may call `write` from several threads.
    """

    def __init__(
        self,
        path_or_dir: str | os.PathLike[str],
        metadata: dict[str, Any],
        chunk_size: int = 128 * 1024,
        split_bytes: int | None = None,
        split_seconds: float | None = None,
        flush_interval_s: float | None = None,
        fsync_chunks: bool = False,
        compression: str = "zstd",
        overwrite: bool = False,
        wal: bool = False,
    ) -> None:
        if not isinstance(chunk_size, int) or chunk_size <= 0:
            raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
        if split_bytes is not None and (not isinstance(split_bytes, int) or split_bytes <= 0):
            raise ValueError(f"split_bytes must be a positive integer or None, got {split_bytes!r}")
        if split_seconds is not None and not split_seconds > 0:
            raise ValueError(f"split_seconds must be > 0 or None, got {split_seconds!r}")
        if flush_interval_s is not None and not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0 or None, got {flush_interval_s!r}")
        compressions = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in compressions:
            raise ValueError(f"compression must be one of {sorted(compressions)}, got {compression!r}")
        target = Path(path_or_dir)
        if target.is_dir() or str(path_or_dir).endswith(os.sep):
            target.mkdir(parents=True, exist_ok=True)
            target = target / DEFAULT_FILE_NAME
        if target.suffix != ".mcap":
            target = target.with_name(target.name + ".mcap")
        if not target.parent.is_dir():
            raise ValueError(f"directory {target.parent} does not exist")
        self._base = target
        self._metadata = _stringify_metadata(metadata)
        self._chunk_size = chunk_size
        self._split_bytes = split_bytes
        self._split_ns = None if split_seconds is None else int(split_seconds * 1e9)
        self._flush_interval_s = flush_interval_s
        self._fsync = fsync_chunks
        self._compression = compressions[compression]
        self._overwrite = overwrite
        self._use_wal = wal  # write-ahead side file (runtime/wal.py): a SIGKILL loses no written message
        self._wal: WalWriter | None = None
        self.wal_bytes_written = 0
        self.wal_peak_bytes = 0
        self._lock = threading.Lock()
        # topic -> (channel id, schema key, message encoding); schema key (name, data, schema encoding) -> schema
        # id. Kept in registration order so a split file re-registers them with the same ids.
        self._channels: dict[str, tuple[int, tuple[str, bytes, str], str]] = {}
        self._schemas: dict[tuple[str, bytes, str], int] = {}
        self.files: list[Path] = []
        self.messages_per_topic: Counter[str] = Counter()
        self.payload_bytes = 0
        self.chunks_flushed = 0
        self.durable_messages = 0  # messages known to be in finished chunks, in the kernel
        self._messages_in_file = 0
        self._file_first_log_ns: int | None = None
        self._last_chunk_mono = time.monotonic()
        self._good_pos = 0  # file offset after the last record run known to be complete (header or chunk)
        self.disk_full: str | None = None
        self._bytes_in_closed_files = 0
        self._closed = False
        self._stream: _DirectFile | None = None
        self._writer: Writer | None = None
        self._open_file()

    # -- files -------------------------------------------------------------------------------------------
    @property
    def splitting(self) -> bool:
        return self._split_bytes is not None or self._split_ns is not None

    def _next_path(self) -> Path:
        if not self.splitting:
            return self._base
        path = self._base.with_name(f"{self._base.stem}_{len(self.files):03d}.mcap")
        if self.files and path.exists() and not self._overwrite:
            # a split must not end the recording: another writer took the name, so this series goes on under a
            # name of its own (session-<pid>_001.mcap, ...), which the readers list beside the other one
            log.warning("%s already exists (another recorder here?); going on as %s-%d_*.mcap", path,
                        self._base.stem, os.getpid())
            self._base = self._base.with_name(f"{self._base.stem}-{os.getpid()}.mcap")
            path = self._base.with_name(f"{self._base.stem}_{len(self.files):03d}.mcap")
        return path

    def _open_file(self) -> None:
        path = self._next_path()
        if path.exists() and not self._overwrite:
            raise ValueError(f"{path} already exists; choose another path or pass overwrite=True")
        try:
            self._stream = _DirectFile(path)
        except OSError as exc:
            raise ValueError(f"cannot create recording {path}: {exc.strerror or exc}") from None
        self._writer = Writer(self._stream, chunk_size=self._chunk_size, compression=self._compression)
        try:
            self._writer.start(profile="", library="mimir-runtime")
            self._writer.add_metadata(METADATA_NAME, self._metadata)
            self._writer.add_metadata(FILE_METADATA_NAME, {"index": str(len(self.files)), "name": path.name})
        except OSError as exc:
            self._stream.close()
            raise ValueError(f"cannot write recording {path}: {exc.strerror or exc}") from None
        for name, data, schema_encoding in self._schemas:
            self._writer.register_schema(name=name, encoding=schema_encoding, data=data)
        for topic, (_cid, key, encoding) in self._channels.items():
            self._writer.register_channel(topic=topic, message_encoding=encoding, schema_id=self._schemas[key])
        if self._use_wal:
            self._wal = WalWriter(wal_path(path), fsync=self._fsync)
            for topic, (cid, key, encoding) in self._channels.items():
                self._wal.channel(WalChannel(cid, topic, key[0], key[2], key[1], encoding))
        self.files.append(path)
        self._messages_in_file = 0
        self._file_first_log_ns = None
        self._good_pos = self._stream.tell()

    def _finish_file(self) -> None:
        assert self._writer is not None and self._stream is not None
        self._writer.finish()
        if self._fsync:
            self._stream.fsync()
        self._bytes_in_closed_files += self._stream.tell()
        self._stream.close()
        if self._wal is not None:  # the file is finished: nothing left to recover
            self.wal_bytes_written += self._wal.bytes_written
            self.wal_peak_bytes = max(self.wal_peak_bytes, self._wal.peak_bytes)
            self._wal.close(delete=True)
            self._wal = None
        self.durable_messages = sum(self.messages_per_topic.values())
        self._writer = None
        self._stream = None

    def _maybe_split(self, log_time_ns: int) -> None:
        if not self.splitting or self._messages_in_file == 0:
            return
        assert self._stream is not None
        too_big = self._split_bytes is not None and self._stream.tell() >= self._split_bytes
        too_long = (
            self._split_ns is not None
            and self._file_first_log_ns is not None
            and log_time_ns - self._file_first_log_ns >= self._split_ns
        )
        if too_big or too_long:
            self._finish_file()
            try:
                self._open_file()
            except Exception:
                self._closed = True  # the previous file is finished and valid; nothing is half-open
                raise

    # -- channels and messages ---------------------------------------------------------------------------
    def channel(
        self, topic: str, schema_name: str, json_schema: dict[str, Any], message_encoding: str = "msgpack"
    ) -> int:
        """Register `topic` once (later calls with the same schema return the same id)."""
        if not isinstance(json_schema, dict):
            raise ValueError(f"json_schema for {topic} must be a dict, got {type(json_schema).__name__}")
        if message_encoding not in ("msgpack", "json"):
            raise ValueError(f"message_encoding must be 'msgpack' or 'json', got {message_encoding!r}")
        data = json.dumps(json_schema, sort_keys=True, separators=(",", ":")).encode()
        return self.raw_channel(topic, schema_name, SCHEMA_ENCODING, data, message_encoding)

    def raw_channel(
        self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes, message_encoding: str
    ) -> int:
        """Register `topic` with a schema given as bytes (e.g. a Foxglove SDK protobuf descriptor set)."""
        if not isinstance(topic, str) or not topic:
            raise ValueError(f"topic must be a non-empty string, got {topic!r}")
        if message_encoding not in MESSAGE_ENCODINGS or schema_encoding not in SCHEMA_ENCODINGS:
            raise ValueError(
                f"encodings must be a schema encoding in {sorted(SCHEMA_ENCODINGS)} and a message encoding in "
                f"{sorted(MESSAGE_ENCODINGS)}, got {schema_encoding!r}/{message_encoding!r}"
            )
        if not isinstance(schema_data, (bytes, bytearray)):
            raise ValueError(f"schema data for {topic} must be bytes, got {type(schema_data).__name__}")
        key = (schema_name, bytes(schema_data), schema_encoding)
        with self._lock:
            self._check_open()
            known = self._channels.get(topic)
            if known is not None:
                if known[1][0] != schema_name or known[2] != message_encoding:
                    raise ValueError(
                        f"topic {topic} is already recorded as {known[1][0]}/{known[2]}, "
                        f"not {schema_name}/{message_encoding}"
                    )
                return known[0]
            assert self._writer is not None
            with self._disk_guard():
                if key not in self._schemas:
                    self._schemas[key] = self._writer.register_schema(
                        name=schema_name, encoding=schema_encoding, data=key[1]
                    )
                cid = self._writer.register_channel(
                    topic=topic, message_encoding=message_encoding, schema_id=self._schemas[key]
                )
            self._channels[topic] = (cid, key, message_encoding)
            if self._wal is not None:
                self._wal.channel(WalChannel(cid, topic, schema_name, schema_encoding, key[1], message_encoding))
            return cid

    def write(self, topic: str, payload: bytes, log_time_ns: int, publish_time_ns: int, sequence: int = 0) -> None:
        """Append one message to `topic` (registered with `channel` first)."""
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise ValueError(f"payload for {topic} must be bytes, got {type(payload).__name__}")
        _check_u64("log_time_ns", log_time_ns)
        _check_u64("publish_time_ns", publish_time_ns)
        if not isinstance(sequence, int) or not 0 <= sequence <= _U32_MAX:
            raise ValueError(f"sequence must be an integer in [0, 2^32), got {sequence!r}")
        with self._lock:
            self._check_open()
            known = self._channels.get(topic)
            if known is None:
                raise ValueError(f"no channel for topic {topic!r}; call channel() first")
            with self._disk_guard():
                self._maybe_split(log_time_ns)
                assert self._writer is not None and self._stream is not None
                before = self._stream.tell()
                if self._wal is not None:
                    self._wal.message(
                        self._messages_in_file, known[0], log_time_ns, publish_time_ns, sequence, bytes(payload)
                    )
                self._writer.add_message(
                    channel_id=known[0],
                    log_time=log_time_ns,
                    data=bytes(payload),
                    publish_time=publish_time_ns,
                    sequence=sequence,
                )
            self.messages_per_topic[topic] += 1
            self.payload_bytes += len(payload)
            self._messages_in_file += 1
            if self._file_first_log_ns is None:
                self._file_first_log_ns = log_time_ns
            if self._stream.tell() != before:
                self._chunk_done()
            elif (
                self._flush_interval_s is not None
                and time.monotonic() - self._last_chunk_mono >= self._flush_interval_s
            ):
                self._flush_chunk()

    def write_json(
        self,
        topic: str,
        schema_name: str,
        json_schema: dict[str, Any],
        obj: Any,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
    ) -> None:
        """Write a Foxglove visualisation message: json encoding, registered on first use."""
        self.channel(topic, schema_name, json_schema, message_encoding="json")
        try:
            data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        except (TypeError, ValueError) as exc:
            raise ValueError(f"message for {topic} is not JSON-serialisable: {exc}") from None
        now = time.time_ns()
        self.write(
            topic,
            data,
            now if log_time_ns is None else log_time_ns,
            (now if log_time_ns is None else log_time_ns) if publish_time_ns is None else publish_time_ns,
        )

    def flush(self) -> None:
        """Close the open chunk now (bounds loss in time when messages are rare)."""
        with self._lock:
            self._check_open()
            self._flush_chunk()

    def _flush_chunk(self) -> None:
        assert self._writer is not None
        with self._disk_guard():
            self._writer.flush()
        self._chunk_done()

    @contextlib.contextmanager
    def _disk_guard(self) -> Iterator[None]:
        """ENOSPC / EFBIG / EDQUOT inside: seal the file (`_disk_full`) and raise DiskFullError instead."""
        try:
            yield
        except OSError as exc:
            if exc.errno not in DISK_FULL_ERRNOS:
                raise
            raise self._disk_full(exc) from None

    def _disk_full(self, exc: OSError) -> DiskFullError:
        """Seal the file at its last whole chunk, keep the side file for `recover`, refuse further writes."""
        assert self._stream is not None
        path = self.files[-1]
        sealed = self._stream.seal_at(self._good_pos)
        self._stream.close()
        self._stream = None
        self._writer = None
        kept_wal = self._wal is not None
        if self._wal is not None:
            self._wal.close(delete=False)
            self._wal = None
        self._closed = True
        total = sum(self.messages_per_topic.values())
        self.disk_full = (
            f"{path}: disk full ({os.strerror(exc.errno or 0)}) after {total} messages; "
            + (
                f"cut back to its last whole chunk ({self.durable_messages} messages) and closed readable"
                if sealed
                else "left unfinished (salvage it with `mimir mcap recover`)"
            )
            + ("; the side file keeps the rest for `mimir mcap recover`" if kept_wal else "")
        )
        return DiskFullError(self.disk_full)

    def _chunk_done(self) -> None:
        self.chunks_flushed += 1
        self.durable_messages = sum(self.messages_per_topic.values())
        self._last_chunk_mono = time.monotonic()
        if self._stream is not None:
            self._good_pos = self._stream.tell()
        if self._fsync and self._stream is not None:
            self._stream.fsync()
        if self._wal is not None:  # after the chunk is in the kernel (and synced, with fsync_chunks)
            self._wal.reset()

    def _check_open(self) -> None:
        if self.disk_full:
            raise DiskFullError(self.disk_full)
        if self._closed:
            raise ValueError(f"recorder for {self._base} is closed")

    # -- lifecycle and counters --------------------------------------------------------------------------
    def close(self) -> None:
        """Finish the current file (summary, indexes, footer). Idempotent."""
        with self._lock:
            if self._closed:
                return
            with self._disk_guard():
                self._finish_file()
            self._closed = True

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def bytes_written(self) -> int:
        """Bytes on disk across all files of the session (open file included, open chunk excluded)."""
        open_bytes = self._stream.tell() if self._stream is not None else 0
        return self._bytes_in_closed_files + open_bytes

    @property
    def closed(self) -> bool:
        """Closed by close(), or after a split that could not open its next file (the files before are valid)."""
        return self._closed

    def counters(self) -> dict[str, Any]:
        """Counters for the recorder node's stats message."""
        with self._lock:
            return {
                "messages": sum(self.messages_per_topic.values()),
                "messages_per_topic": dict(self.messages_per_topic),
                "durable_messages": self.durable_messages,
                "payload_bytes": self.payload_bytes,
                "bytes_written": self.bytes_written,
                "chunks_flushed": self.chunks_flushed,
                "wal_bytes_written": self.wal_bytes_written + (self._wal.bytes_written if self._wal else 0),
                "wal_peak_bytes": max(self.wal_peak_bytes, self._wal.peak_bytes if self._wal else 0),
                "files": [str(p) for p in self.files],
            }
