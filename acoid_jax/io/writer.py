"""MCAP log writer: JSON messages with jsonschema schemas, zstd chunks, atomic finish.

The log is written to ``NAME.mcap.tmp`` and renamed to ``NAME.mcap`` only by
``finish``, so a finished name always means a finished file; a run killed midway leaves
a ``.tmp`` whose complete chunks ``iter_frames(..., allow_partial=True)`` still reads.
Same messages in, same bytes out: nothing time- or host-dependent is written.
"""

from __future__ import annotations

import json
import os

from acoid_jax.io.schemas import schema_for_topic


def encode(msg: dict) -> bytes:
    """Compact, deterministic JSON (insertion order kept, no NaN)."""
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


class LogWriter:
    """``w = LogWriter(path); w.write(topic, ns, msg) ...; w.finish(summary)``.

    Channels are registered on first use (schema chosen by topic). ``abort`` closes the
    temporary file and leaves it for inspection.
    """

    def __init__(self, path: str, chunk_size: int = 1 << 20):
        from mcap.writer import CompressionType, Writer

        import acoid_jax

        self.path = path
        self.tmp = path + ".tmp"
        self._f = open(self.tmp, "wb")  # noqa: SIM115 - closed in finish / abort
        self._w = Writer(
            self._f,
            chunk_size=chunk_size,
            compression=CompressionType.ZSTD,
            enable_crcs=True,
            enable_data_crcs=True,  # any flipped byte in the data section is detected
        )
        self._w.start(profile="", library=f"acoid_jax {acoid_jax.__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            name, schema = schema_for_topic(topic)
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._w.register_schema(
                    name=name, encoding="jsonschema", data=json.dumps(schema).encode()
                )
                self._schemas[name] = sid
            cid = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
        return cid

    def write(self, topic: str, ns: int, msg: dict | bytes) -> None:
        """One message: a dict, or bytes already encoded exactly as ``encode`` would."""
        data = msg if isinstance(msg, bytes) else encode(msg)
        self._w.add_message(self._channel(topic), log_time=ns, publish_time=ns, data=data)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def write_metadata(self, ns: int, meta: dict) -> None:
        """The run's metadata: as the ``/metadata`` message (for Foxglove and plain
        readers) and as an MCAP metadata record, which goes to disk at once, outside any
        chunk, so even a log cut off before its first chunk still says what it is."""
        self.write("/metadata", ns, meta)
        self._w.add_metadata("metadata", {"json": json.dumps(meta)})

    def finish(self, summary: dict | None = None) -> str:
        """Write the summary (MCAP metadata record ``summary``), close, rename; the path."""
        if summary is not None:
            self._w.add_metadata("summary", {"json": json.dumps(summary, sort_keys=True)})
        self._w.finish()
        self._f.close()
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        if not self._f.closed:
            self._f.close()
