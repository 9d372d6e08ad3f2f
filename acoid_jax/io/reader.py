"""Streaming reader of simulation logs: frames in time order, never the whole log in memory.

Every failure (missing file, truncated or corrupt MCAP, undecodable message) raises
``LogError`` with the file's name. A finished log ends with the MCAP footer and magic;
one without (a killed run's ``.tmp``) is refused unless ``allow_partial=True``, which
reads every complete chunk and stops at the cut.

Every reading path checks a finished log whole before it returns anything from it
(``verify``): the record framing from the header to the footer, the data section CRC
(DataEnd), the summary CRC (Footer), the footer's offsets and the closing magic; chunks
are checked against their uncompressed CRC as they are decoded. The metadata record has
no CRC of its own: in a finished log the data section CRC covers it, in any log it must
equal the ``/metadata`` message of the first (CRC-checked) chunk when that chunk is
there, and its keys must have the types the readers rely on.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Iterator
from typing import NamedTuple

import numpy as np

from acoid_jax.io.schemas import decode_f16

_MAGIC = b"\x89MCAP0\r\n"


class LogError(Exception):
    """A simulation log that cannot be read; the message names the file."""


class VehicleFrame(NamedTuple):
    """One equipped vehicle's detections at one time (n detections, A appearance dim)."""

    vid: str
    pose: np.ndarray  # float64[4] (x, y, z, yaw) global, ground truth only
    track_id: np.ndarray  # int64[n] vehicle-local tracker id
    object_id: np.ndarray  # int64[n] ground-truth global id, -1 for false positives
    cls: np.ndarray  # int64[n]
    pos: np.ndarray  # float32[n,3] vehicle frame (x fwd, y left, z up), metres
    size: np.ndarray  # float32[n,3] (l, w, h)
    yaw: np.ndarray  # float32[n] relative to the vehicle
    appearance: np.ndarray  # float32[n,A]


class Frame(NamedTuple):
    step: int  # frame index in the log: 0, 1, 2, ... at the log's hz
    time: float  # simulation time, seconds
    vehicles: dict  # {vid: VehicleFrame}, the equipped vehicles present


def _complete(path: str) -> bool:
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < 2 * len(_MAGIC):
            return False
        f.seek(-len(_MAGIC), os.SEEK_END)
        return f.read(len(_MAGIC)) == _MAGIC


_HEADER, _FOOTER, _MESSAGE, _CHUNK, _DATA_END, _SUMMARY_OFFSET = 0x01, 0x02, 0x05, 0x06, 0x0F, 0x0E
_BLOCK = 1 << 20


def _crc_of(f, length: int, crc: int) -> int:
    """Read `length` bytes of `f` (which must be there) into a running CRC32."""
    while length:
        block = f.read(min(length, _BLOCK))
        if not block:
            raise LogError("ends inside a record")
        crc = zlib.crc32(block, crc)
        length -= len(block)
    return crc


def verify(path: str) -> None:
    """Check a finished log whole: framing, data section CRC, summary CRC, footer.

    Walks the records by their opcode and length (never trusting a length past the
    end of the file): the header first, DataEnd ends the data section and must carry
    the CRC of every byte before it, the summary section holds no data records, the
    footer's summary start and summary-offset start point where those sections are,
    its summary CRC matches, and the closing magic ends the file. Raises LogError."""
    path = os.fspath(path)
    try:
        _verify(path)
    except LogError as exc:
        raise LogError(f"{path}: corrupt MCAP log ({exc})") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _verify(path: str) -> None:
    size = os.path.getsize(path)
    end = size - len(_MAGIC)  # where the closing magic starts
    with open(path, "rb") as f:
        if f.read(len(_MAGIC)) != _MAGIC:
            raise LogError("not an MCAP file (bad magic at the start)")
        crc, pos, first = zlib.crc32(_MAGIC), len(_MAGIC), True
        while True:  # the data section, up to and including DataEnd
            head = f.read(9)
            if len(head) < 9 or pos + 9 > end:
                raise LogError(f"no DataEnd record (the data section runs into byte {pos})")
            op, length = head[0], struct.unpack("<Q", head[1:])[0]
            if pos + 9 + length > end:
                raise LogError(f"record at byte {pos} runs past the end of the file")
            if (op == _HEADER) != first:
                raise LogError(f"the header is not (only) the first record (byte {pos})")
            first = False
            if op == _DATA_END:
                body = f.read(length)
                if length < 4:
                    raise LogError("DataEnd record too short")
                (want,) = struct.unpack("<I", body[:4])
                if want != crc:
                    raise LogError(
                        f"data section CRC mismatch (stored {want:#010x}, computed {crc:#010x})"
                    )
                pos += 9 + length
                break
            if op == _FOOTER:
                raise LogError(f"footer before the DataEnd record at byte {pos}")
            crc = _crc_of(f, length, zlib.crc32(head, crc))
            pos += 9 + length
        summary_start, offsets_start, scrc = pos, 0, 0
        while True:  # the summary section, up to and including the footer
            head = f.read(9)
            if len(head) < 9 or pos + 9 > end:
                raise LogError(f"no footer record (the summary runs into byte {pos})")
            op, length = head[0], struct.unpack("<Q", head[1:])[0]
            if pos + 9 + length > end:
                raise LogError(f"record at byte {pos} runs past the end of the file")
            if op == _FOOTER:
                if length != 20 or pos + 9 + 20 != end:
                    raise LogError(f"the footer at byte {pos} is not followed by the end magic")
                body = f.read(20)
                start, off_start, want = struct.unpack("<QQI", body)
                has_summary = pos > summary_start
                if start != (summary_start if has_summary else 0):
                    raise LogError(f"footer: summary start {start}, expected {summary_start}")
                if off_start != offsets_start and not (not offsets_start and off_start == pos):
                    raise LogError(
                        f"footer: summary offset start {off_start}, expected {offsets_start}"
                    )
                got = zlib.crc32(head + body[:16], scrc)
                if want != got:
                    raise LogError(
                        f"summary CRC mismatch (stored {want:#010x}, computed {got:#010x})"
                    )
                if f.read(len(_MAGIC)) != _MAGIC:
                    raise LogError("bad magic at the end")
                return
            if op in (_HEADER, _MESSAGE, _CHUNK, _DATA_END):
                raise LogError(f"data record (opcode {op:#04x}) in the summary at byte {pos}")
            if op == _SUMMARY_OFFSET and not offsets_start:
                offsets_start = pos
            elif op != _SUMMARY_OFFSET and offsets_start:
                raise LogError(f"summary record after the summary offsets at byte {pos}")
            scrc = _crc_of(f, length, zlib.crc32(head, scrc))
            pos += 9 + length


_META_TYPES = {  # key: (types, check) for the metadata keys the readers rely on
    "appearance_dim": (int, lambda v: v >= 0),
    "seed": (int, None),
    "hz": ((int, float), lambda v: v > 0),
    "frames": (int, lambda v: v >= 0),
    "format": (str, None),
    "scenario": (str, None),
    "equipped": (list, lambda v: all(isinstance(x, str) for x in v)),
    "class_names": (list, lambda v: all(isinstance(x, str) for x in v)),
}


def _check_metadata(path: str, meta) -> dict:
    """The metadata dict, if its keys have the types the readers rely on."""
    if not isinstance(meta, dict):
        raise LogError(f"{path}: the metadata is not a JSON object")
    if "appearance_dim" not in meta:
        raise LogError(f"{path}: the metadata has no 'appearance_dim' (corrupt or not ours)")
    for key, (kinds, ok) in _META_TYPES.items():
        if key not in meta:
            continue
        v = meta[key]
        if isinstance(v, bool) or not isinstance(v, kinds) or (ok is not None and not ok(v)):
            raise LogError(f"{path}: metadata {key!r} has a bad value {v!r} (corrupt log?)")
    return meta


def iter_messages(
    path: str, topics=None, allow_partial: bool = False
) -> Iterator[tuple[str, int, dict]]:
    """(topic, log_time ns, decoded message) in file order (= time order for our logs).

    ``topics``: a set of topic names, or a callable ``topic -> bool``, or None for all.
    """
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise LogError(f"{path}: no such log file")
    want = topics if callable(topics) or topics is None else set(topics).__contains__
    try:
        complete = _complete(path)
        if not allow_partial and not complete:
            raise LogError(
                f"{path}: truncated or unfinished MCAP log (no footer); a killed run leaves "
                "this, read its complete chunks with allow_partial=True"
            )
        if complete:
            verify(path)  # nothing is yielded from a damaged finished log
        channels: dict[int, str] = {}
        with open(path, "rb") as f:
            reader = StreamReader(f, validate_crcs=True)
            try:
                for rec in reader.records:
                    if isinstance(rec, Channel):
                        channels[rec.id] = rec.topic
                    elif isinstance(rec, Message):
                        topic = channels[rec.channel_id]
                        if want is None or want(topic):
                            yield topic, rec.log_time, json.loads(rec.data)
            except (EndOfFile, struct.error):  # ran out of bytes: the cut of a partial log
                if not allow_partial:
                    raise
    except LogError:
        raise
    except EndOfFile:
        raise LogError(f"{path}: truncated MCAP log (ends inside a record)") from None
    except Exception as exc:  # mcap, zstd, json and struct errors all mean corruption
        raise LogError(f"{path}: corrupt MCAP log ({type(exc).__name__}: {exc})") from None


def read_metadata(path: str) -> dict:
    """The run's metadata: scenario, seed, sumo_version, sensor, hz, equipped, ...

    Read from the MCAP metadata record written right after the header (also present in
    a log cut off early), else from the ``/metadata`` message. A finished log is
    verified whole first; in any log the record must equal the ``/metadata`` message of
    the first chunk (CRC-checked) when that chunk is complete, and its keys must have
    the expected types."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise LogError(f"{path}: no such log file")
    channels: dict[int, str] = {}
    record = message = None
    try:
        if _complete(path):
            verify(path)
        with open(path, "rb") as f:
            try:
                for rec in StreamReader(f, validate_crcs=True).records:
                    if isinstance(rec, Metadata) and rec.name == "metadata" and record is None:
                        record = json.loads(rec.metadata["json"])
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec.topic
                    elif isinstance(rec, Message) and channels.get(rec.channel_id) == "/metadata":
                        message = json.loads(rec.data)
                        break
                    elif isinstance(rec, Message) and record is not None:
                        break  # /metadata is the first message our writer logs
            except (EndOfFile, struct.error):  # a partial log cut before its first chunk
                if record is None:
                    raise
    except LogError:
        raise
    except Exception as exc:
        raise LogError(f"{path}: cannot read the metadata ({type(exc).__name__}: {exc})") from None
    if record is not None and message is not None and record != message:
        raise LogError(f"{path}: the metadata record disagrees with the /metadata message")
    meta = record if record is not None else message
    if meta is None:
        raise LogError(f"{path}: no metadata in this log")
    return _check_metadata(path, meta)


def read_summary(path: str) -> dict:
    """The run summary stored in the finished log's ``summary`` metadata record."""
    from mcap.reader import make_reader

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise LogError(f"{path}: no such log file")
    if not _complete(path):
        raise LogError(f"{path}: no summary: truncated or unfinished MCAP log (no footer)")
    verify(path)
    try:
        with open(path, "rb") as f:
            for rec in make_reader(f).iter_metadata():
                if rec.name == "summary":
                    summary = json.loads(rec.metadata["json"])
                    break
            else:
                summary = None
    except Exception as exc:
        raise LogError(f"{path}: cannot read the summary ({type(exc).__name__}: {exc})") from None
    if summary is None:
        raise LogError(f"{path}: no summary record (unfinished log?)")
    if not isinstance(summary, dict):
        raise LogError(f"{path}: the summary is not a JSON object")
    return summary


def _vehicle_frame(vid: str, pose, msg: dict, dim: int) -> VehicleFrame:
    n = len(msg["track_id"])
    return VehicleFrame(
        vid=vid,
        pose=np.asarray(pose, dtype=np.float64),
        track_id=np.asarray(msg["track_id"], dtype=np.int64),
        object_id=np.asarray(msg["object_id"], dtype=np.int64),
        cls=np.asarray(msg["cls"], dtype=np.int64),
        pos=np.asarray(msg["pos"], dtype=np.float32).reshape(n, 3),
        size=np.asarray(msg["size"], dtype=np.float32).reshape(n, 3),
        yaw=np.asarray(msg["yaw"], dtype=np.float32).reshape(n),
        appearance=decode_f16(msg["appearance"], (n, dim)),
    )


def iter_frames(path: str, allow_partial: bool = False) -> Iterator[Frame]:
    """Frames in time order. A frame is complete once every vehicle its pose message lists
    has its detections; an incomplete frame is an error (or, with ``allow_partial``, the
    cut-off end of an unfinished log and dropped)."""
    dim = read_metadata(path)["appearance_dim"]  # checked: an int >= 0

    def want(topic: str) -> bool:
        return topic == "/ground_truth/poses" or topic.endswith("/detections")

    pending, poses, step, time = {}, {}, None, 0.0
    for topic, _ns, msg in iter_messages(path, want, allow_partial=allow_partial):
        if topic == "/ground_truth/poses":
            if step is not None:
                raise LogError(f"{path}: frame {step} is incomplete (missing detections)")
            try:
                step, time = int(msg["step"]), float(msg["time"])
                poses = dict(zip(msg["vehicle"], msg["pose"], strict=True))
            except (KeyError, ValueError, TypeError) as exc:
                raise LogError(f"{path}: malformed poses message: {exc!r}") from None
            pending = {}
        else:
            vid = msg.get("vehicle") if isinstance(msg, dict) else None
            if step is None or msg["step"] != step or vid not in poses:
                raise LogError(f"{path}: detections of {vid} outside their frame")
            try:
                pending[vid] = _vehicle_frame(vid, poses[vid], msg, dim)
            except (KeyError, ValueError, TypeError) as exc:
                raise LogError(f"{path}: malformed detections at step {step}: {exc}") from None
        if step is not None and len(pending) == len(poses):
            yield Frame(step, time, {v: pending[v] for v in poses})
            step = None
    if step is not None and not allow_partial:
        raise LogError(f"{path}: the last frame ({step}) is incomplete")
