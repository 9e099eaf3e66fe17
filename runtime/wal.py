"""The recorder's write-ahead side file: what the open MCAP chunk holds, already in the kernel.

The mcap Writer keeps the open chunk in memory until it is full or flushed, so a SIGKILLed recorder loses it
(measured: 0.6 s at 8 Hz). `McapRecorder(wal=True)` therefore also appends every message, as it is written,
to `<file>.mcap.wal` with one `os.write` (no Python buffer: page-cache writes survive a SIGKILL) and truncates
the side file each time a chunk reaches the file, so it never holds more than about one chunk. A finished
recording deletes it. `recover` (runtime/recording.py) reads the MCAP file up to its last whole chunk and
then appends the side file's messages whose per-file index is past what the chunks held.

Format: magic `MIMIRWAL` + u32 version, then records `u8 kind, u32 length, u32 crc32(body), body`; kind 1 is a
channel (JSON: id, topic, schema name/encoding/data, message encoding), kind 2 a message (`<QIQQI` index,
channel id, log time, publish time, sequence, then the payload bytes as they were recorded). A torn last
record (CRC or length) ends the read.
"""

from __future__ import annotations

import base64
import binascii
import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

WAL_MAGIC = b"MIMIRWAL"
WAL_VERSION = 1
WAL_SUFFIX = ".wal"
_REC = struct.Struct("<BII")
_MSG = struct.Struct("<QIQQI")
KIND_CHANNEL, KIND_MESSAGE = 1, 2


def wal_path(mcap_path: str | os.PathLike[str]) -> Path:
    """The side file of an MCAP file: `<name>.mcap.wal` next to it."""
    p = Path(mcap_path)
    return p.with_name(p.name + WAL_SUFFIX)


@dataclass(frozen=True)
class WalChannel:
    id: int
    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


@dataclass(frozen=True)
class WalMessage:
    index: int
    channel_id: int
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass
class WalContents:
    channels: dict[int, WalChannel] = field(default_factory=dict)
    messages: list[WalMessage] = field(default_factory=list)
    torn: bool = False  # the last record was incomplete (killed mid-write) or failed its CRC
    error: str | None = None


class WalWriter:
    """Appends channel and message records with one write each; `reset` truncates after a chunk is durable."""

    def __init__(self, path: str | os.PathLike[str], fsync: bool = False) -> None:
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        self._fsync = fsync
        self._channels: dict[int, bytes] = {}
        self.bytes_written = 0  # everything ever appended (the side file's I/O cost)
        self.peak_bytes = 0  # the largest the file got between truncations (its disk cost)
        self._size = 0
        self.resets = 0
        self._write(WAL_MAGIC + struct.pack("<I", WAL_VERSION))

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self.bytes_written += len(data)
        self._size += len(data)
        self.peak_bytes = max(self.peak_bytes, self._size)

    @staticmethod
    def _record(kind: int, body: bytes) -> bytes:
        return _REC.pack(kind, len(body), zlib.crc32(body)) + body

    def channel(self, ch: WalChannel) -> None:
        record: dict[str, object] = {
            "id": ch.id,
            "topic": ch.topic,
            "schema_name": ch.schema_name,
            "schema_encoding": ch.schema_encoding,
            "message_encoding": ch.message_encoding,
        }
        try:  # JSON schemas stay readable text; binary ones (protobuf descriptor sets) travel as base64
            record["schema_data"] = ch.schema_data.decode()
        except UnicodeDecodeError:
            record["schema_data_b64"] = base64.b64encode(ch.schema_data).decode()
        body = json.dumps(record, separators=(",", ":")).encode()
        rec = self._record(KIND_CHANNEL, body)
        self._channels[ch.id] = rec
        self._write(rec)

    def message(
        self, index: int, channel_id: int, log_time: int, publish_time: int, sequence: int, data: bytes
    ) -> None:
        body = _MSG.pack(index, channel_id, log_time, publish_time, sequence) + data
        self._write(self._record(KIND_MESSAGE, body))

    def reset(self) -> None:
        """Everything so far is in finished MCAP chunks: drop it, keep the channel definitions."""
        os.ftruncate(self._fd, 0)
        self._size = 0
        self.resets += 1
        self._write(WAL_MAGIC + struct.pack("<I", WAL_VERSION) + b"".join(self._channels.values()))
        if self._fsync:
            os.fsync(self._fd)

    def close(self, delete: bool) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        if delete:
            self.path.unlink(missing_ok=True)


def read_wal(path: str | os.PathLike[str]) -> WalContents:
    """Parse a side file up to its first torn record; a missing file is empty contents."""
    out = WalContents()
    p = Path(path)
    if not p.is_file():
        return out
    data = p.read_bytes()
    if data[:8] != WAL_MAGIC or len(data) < 12:
        out.torn, out.error = True, "bad magic"
        return out
    pos = 12
    while pos < len(data):
        if pos + _REC.size > len(data):
            out.torn, out.error = True, "torn record header"
            break
        kind, length, crc = _REC.unpack_from(data, pos)
        body = data[pos + _REC.size : pos + _REC.size + length]
        if len(body) != length or zlib.crc32(body) != crc:
            out.torn, out.error = True, "torn or corrupt record"
            break
        pos += _REC.size + length
        if kind == KIND_CHANNEL:
            try:
                d = json.loads(body)
                schema_data = (
                    base64.b64decode(d["schema_data_b64"], validate=True)
                    if "schema_data_b64" in d
                    else d["schema_data"].encode()
                )
                out.channels[int(d["id"])] = WalChannel(
                    int(d["id"]), d["topic"], d["schema_name"], d["schema_encoding"], schema_data, d["message_encoding"]
                )
            except (ValueError, KeyError, TypeError, binascii.Error) as exc:
                out.torn, out.error = True, f"bad channel record: {exc}"
                break
        elif kind == KIND_MESSAGE and length >= _MSG.size:
            index, cid, log_t, pub_t, seq = _MSG.unpack_from(body, 0)
            out.messages.append(WalMessage(index, cid, log_t, pub_t, seq, bytes(body[_MSG.size :])))
        else:
            out.torn, out.error = True, f"unknown record kind {kind}"
            break
    return out
