"""MCAP recording of a process's published streams (``--record FILE.mcap``).

Every message is JSON with a JSON schema (``jsonschema`` encoding), so Foxglove and
the ``mcap`` CLI open the files: state packets decoded to ``{seq, j, sample_time_ns,
x, flags, side, session}`` (``common.runtime.recording.STATE_JSON_SCHEMA``), telemetry and netem
stats as they are published. Topics are the Zenoh key expressions.

The control loop only appends to a queue; a writer thread serialises and writes, so
recording costs the 1 kHz loop about a deque append per message. Chunks are small
(``chunk_size`` 64 KiB, uncompressed), so a SIGKILL loses at most the chunk being
filled (well under a second of data); ``close()`` (on SIGINT/SIGTERM through the
process's normal exit) flushes it and writes the summary section.
Log and publish times are wall-clock ns (``time.time_ns``), as viewers expect; the
monotonic sample time stays inside each message.
"""
from __future__ import annotations

import json
import threading
import time
from collections import deque
from pathlib import Path

from common.errors import UserError
from common.wire.packet import StatePacket

CHUNK_SIZE = 64 * 1024


def _default(o):
    try:
        import numpy as np
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class Recorder:
    """An MCAP file being written by a background thread."""

    def __init__(self, path: str | Path, chunk_size: int = CHUNK_SIZE):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "wb")
        except OSError as exc:
            raise UserError(f"--record {path}: cannot write: {exc.strerror or exc}") from None
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.NONE)
        self._writer.start(profile="", library="bilateral")
        self._lock = threading.Lock()  # register_* vs the writer thread
        self._queue: deque = deque()
        self._wake = threading.Event()
        self._stop = False
        self._seq: dict[int, int] = {}
        self.written = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def channel(self, topic: str, schema_name: str, schema: dict) -> int:
        with self._lock:
            sid = self._writer.register_schema(name=schema_name, encoding="jsonschema",
                                               data=json.dumps(schema).encode())
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._seq[cid] = 0
        return cid

    def write(self, channel_id: int, message, kind: str = "json", log_time_ns: int | None = None) -> None:
        """Queue one message: a dict (JSON), bytes (already JSON), or with ``kind="packet"``
        a ``StatePacket`` (converted in the writer thread)."""
        self._queue.append((channel_id, message, kind, time.time_ns() if log_time_ns is None else log_time_ns))
        if len(self._queue) > 256:
            self._wake.set()

    def _encode(self, message, kind: str) -> bytes:
        if kind == "packet":
            message = packet_json(message)
        if isinstance(message, (bytes, bytearray, memoryview)):
            return bytes(message)
        return json.dumps(message, separators=(",", ":"), default=_default, allow_nan=False).encode()

    def _flush_queue(self) -> None:
        q = self._queue
        while q:
            cid, message, kind, t = q.popleft()
            try:
                data = self._encode(message, kind)
            except (TypeError, ValueError):
                self.errors += 1
                continue
            seq = self._seq.get(cid, 0)
            self._seq[cid] = seq + 1
            with self._lock:
                self._writer.add_message(channel_id=cid, log_time=t, data=data, publish_time=t, sequence=seq)
            self.written += 1

    def _run(self) -> None:
        while not self._stop:
            self._wake.wait(0.05)
            self._wake.clear()
            self._flush_queue()

    def close(self) -> None:
        if self._fh.closed:
            return
        self._stop = True
        self._wake.set()
        self._thread.join(timeout=5.0)
        self._flush_queue()
        with self._lock:
            self._writer.finish()
        self._fh.close()


def packet_json(pkt: StatePacket) -> dict:
    """A state packet as the JSON that recordings carry."""
    return {"seq": pkt.seq, "j": pkt.sample_index, "sample_time_ns": pkt.sample_time_ns,
            "x": list(pkt.x), "flags": pkt.flags, "side": pkt.side.name.lower(), "session": pkt.session}


STATE_JSON_SCHEMA = {
    "type": "object",
    "properties": {"seq": {"type": "integer"}, "j": {"type": "integer"},
                   "sample_time_ns": {"type": "integer"},
                   "x": {"type": "array", "items": {"type": "number"}},
                   "flags": {"type": "integer"}, "side": {"type": "string"},
                   "session": {"type": "integer"}, "error": {"type": "string"}},
}
