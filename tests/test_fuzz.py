"""Fuzz suite (CI): damaged logs, checkpoints and configs give the same data or our error.

One tiny simulator log per module (plus the same messages rewritten in small chunks, so
truncations fall between chunks too). Every case is seeded. For every damaged copy,
every reading path (metadata, summary, frames, pairs, dataset build) must return exactly
what it returns for the clean file, or raise the project's own error (LogError /
DataError) -- never another exception, never different data. The same for checkpoints
(CheckpointError / ConfigError) and TOML configs (ConfigError). Each category prints its
case counts (visible without ``-s``) and records them as test properties.
"""

from __future__ import annotations

import dataclasses
import hashlib
import struct
import traceback
import zlib

import jax
import numpy as np
import pytest
from _tiny import TINY_SCENE

from acoid_jax import checkpoint, data, model, train
from acoid_jax import config as C
from acoid_jax.io import (
    LogError,
    LogWriter,
    iter_frames,
    iter_messages,
    read_metadata,
    read_summary,
)
from acoid_jax.sim import run_scenario

TINY = TINY_SCENE  # the smallest scene that has pairs
MAGIC = b"\x89MCAP0\r\n"
OPCODES = {
    0x01: "header",
    0x02: "footer",
    0x03: "schema",
    0x04: "channel",
    0x05: "message",
    0x06: "chunk",
    0x07: "message_index",
    0x08: "chunk_index",
    0x0B: "statistics",
    0x0C: "metadata",
    0x0D: "metadata_index",
    0x0E: "summary_offset",
    0x0F: "data_end",
}
OURS = (LogError, data.DataError)


def records(blob: bytes) -> list[tuple[str, int, int]]:
    """(kind, start, end) of every record, parsed from the opcodes and lengths; the
    kinds in the summary section are prefixed "summary." (schema, channel, ...)."""
    out, pos, summary = [], len(MAGIC), False
    while pos < len(blob) - len(MAGIC):
        op, length = blob[pos], struct.unpack("<Q", blob[pos + 1 : pos + 9])[0]
        kind = OPCODES.get(op, f"op{op:#x}")
        out.append(
            (f"summary.{kind}" if summary and kind != "footer" else kind, pos, pos + 9 + length)
        )
        summary = summary or op == 0x0F
        pos += 9 + length
    assert pos == len(blob) - len(MAGIC) and blob[pos:] == MAGIC
    return out


def rechunk(src, dst, chunk_size=4096) -> None:
    """The same messages, metadata and summary through our writer in small chunks."""
    meta, summary = read_metadata(src), read_summary(src)
    w = LogWriter(str(dst), chunk_size=chunk_size)
    for topic, ns, msg in iter_messages(src):
        if topic == "/metadata":
            w.write_metadata(ns, msg)
            assert msg == meta
        else:
            w.write(topic, ns, msg)
    w.finish(summary)


# ----------------------------------------------------------------------------------
# The reading paths and a digest of what each returns.


def _arrays_digest(h, arrays) -> None:
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())


def frames_digest(frames) -> list[str]:
    out = []
    for fr in frames:
        h = hashlib.sha256(repr((fr.step, fr.time, list(fr.vehicles))).encode())
        for vf in fr.vehicles.values():
            h.update(vf.vid.encode())
            _arrays_digest(h, vf[1:])
        out.append(h.hexdigest())
    return out


def pairs_digest(got) -> str:
    items, counts = got
    h = hashlib.sha256(repr(dataclasses.asdict(counts)).encode())
    for ego, col, run, step in items:
        _arrays_digest(h, (*ego, *col))
        h.update(repr((run, step)).encode())
    return h.hexdigest()


class Paths:
    """Every reading path of a log, as name -> path -> comparable value."""

    def __init__(self, root):
        self.root = root
        self.cfg = C.DataConfig(window=3, slots=8, stride=2, cache=str(root / "cache"))
        self.builds = 0

    def build(self, path):
        self.builds += 1
        folder, manifest = data.build({"train": [path]}, self.cfg, "fuzz", log=lambda *_: None)
        split = data.load_split(folder / manifest["splits"]["train"])
        h = hashlib.sha256(repr(manifest["counts"]).encode())
        _arrays_digest(h, (*split.ego, *split.collab, split.run, split.step))
        return h.hexdigest()

    def all(self):
        return {
            "metadata": read_metadata,
            "summary": read_summary,
            "frames": lambda p: frames_digest(iter_frames(p)),
            "pairs": lambda p: pairs_digest(data.pairs_from_log(p, self.cfg, 0)),
            "build": self.build,
        }


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    summary = run_scenario(TINY, 2.0, 7, str(root / "sim"), scene_hz=0)
    multi = root / "multi.mcap"
    rechunk(summary["path"], multi)
    paths = Paths(root)
    out = {}
    for name, p in (("sim", summary["path"]), ("multi", str(multi))):
        blob = open(p, "rb").read()
        ref = {k: fn(p) for k, fn in paths.all().items()}
        ref["partial"] = frames_digest(iter_frames(p, allow_partial=True))
        assert ref["partial"] == ref["frames"] and len(ref["frames"]) == summary["frames"]
        out[name] = dict(blob=blob, ref=ref, records=records(blob))
    assert out["sim"]["ref"] == out["multi"]["ref"] | {"build": out["sim"]["ref"]["build"]}
    assert sum(k == "chunk" for k, *_ in out["multi"]["records"]) >= 4
    return dict(root=root, paths=paths, logs=out)


class Tally:
    """Outcomes per category; failures keep a one-line description each."""

    def __init__(self, name):
        self.name, self.cases, self.same, self.errors, self.failures = name, 0, 0, 0, []

    def report(self, capsys, record_property):
        line = (
            f"fuzz[{self.name}]: {self.cases} cases; reads: {self.same} same data, "
            f"{self.errors} own errors, {len(self.failures)} failures"
        )
        record_property(f"fuzz_{self.name}", line)
        with capsys.disabled():
            print("\n" + line)
        assert not self.failures, "\n".join(self.failures[:20])


def check_log(tally: Tally, fx, which: str, blob: bytes, what: str, partial_prefix=False):
    """Write `blob` to a new file and run every reading path on it."""
    tally.cases += 1
    path = fx["root"] / f"case{tally.name}-{tally.cases}.mcap"
    path.write_bytes(blob)
    ref = fx["logs"][which]["ref"]
    paths = fx["paths"].all()
    if partial_prefix:  # a cut log read with allow_partial: a prefix of the frames
        paths["partial"] = lambda p: frames_digest(iter_frames(p, allow_partial=True))
    for name, fn in paths.items():
        try:
            got = fn(str(path))
        except OURS:
            tally.errors += 1
            continue
        except Exception as exc:
            tb = traceback.extract_tb(exc.__traceback__)[-1]
            tally.failures.append(
                f"{which} {what} {name}: {type(exc).__name__}: {exc} at {tb.filename}:{tb.lineno}"
            )
            continue
        if name == "partial":
            ok = got == ref["frames"][: len(got)]
        else:
            ok = got == ref[name]
        if ok:
            tally.same += 1
        else:
            tally.failures.append(f"{which} {what} {name}: different data")
    path.unlink()


def flip(blob: bytes, pos: int, bit: int) -> bytes:
    b = bytearray(blob)
    b[pos] ^= 1 << bit
    return bytes(b)


def recrc(blob: bytes) -> bytes:
    """`blob` with its data section CRC recomputed: only the inner checks remain."""
    (start,) = [s for kind, s, _ in records(blob) if kind == "data_end"]
    crc = struct.pack("<I", zlib.crc32(blob[:start]))
    return blob[: start + 9] + crc + blob[start + 13 :]


# ----------------------------------------------------------------------------------
# Logs.


def test_truncations(logs, capsys, record_property):
    """Cut at every record boundary (and one byte either side) and at random offsets;
    with allow_partial the frames read must be a prefix of the clean ones."""
    t, rng = Tally("truncate"), np.random.default_rng(1)
    for which in ("sim", "multi"):
        blob = logs["logs"][which]["blob"]
        cuts = {0, 1, len(MAGIC), len(blob) - 1, len(blob) - len(MAGIC)}
        for _kind, start, end in logs["logs"][which]["records"]:
            cuts |= {start, start + 1, end - 1}
        cuts |= set(rng.integers(0, len(blob), 12 if which == "sim" else 20).tolist())
        for cut in sorted(cuts):
            check_log(t, logs, which, blob[:cut], f"cut at {cut}", partial_prefix=True)
    t.report(capsys, record_property)
    assert t.cases >= 150


def test_bit_flips_and_overwrites_in_every_record_type(logs, capsys, record_property):
    """In each record: a flip in the opcode or length, flips in the body, and random
    overwrites; every record type of both files is hit."""
    t, rng = Tally("flip"), np.random.default_rng(2)
    kinds = set()
    for which in ("sim", "multi"):
        blob = logs["logs"][which]["blob"]
        recs = logs["logs"][which]["records"]
        if which == "multi":  # the multi-chunk copy: every third record is enough
            recs = recs[::3]
        for kind, start, end in recs:
            kinds.add(kind)
            head = int(rng.integers(start, start + 9))
            check_log(t, logs, which, flip(blob, head, int(rng.integers(8))), f"{kind} head")
            for pos in rng.integers(start + 9, end, 2 if end - start > 40 else 1):
                check_log(t, logs, which, flip(blob, int(pos), int(rng.integers(8))), kind)
            n = int(rng.integers(1, min(16, end - start) + 1))
            at = int(rng.integers(start, end - n + 1))
            junk = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            check_log(t, logs, which, blob[:at] + junk + blob[at + n :], f"{kind} overwrite")
    magic_cases = [(0, 3), (len(logs["logs"]["sim"]["blob"]) - 2, 0)]
    for pos, bit in magic_cases:
        check_log(t, logs, "sim", flip(logs["logs"]["sim"]["blob"], pos, bit), "magic")
    # (the data section's schema and channel records are inside the chunks: see below)
    want = {"header", "metadata", "chunk", "message_index", "data_end"}
    want |= {"summary.schema", "summary.channel", "summary.chunk_index", "footer"}
    want |= {"summary.metadata_index", "summary.summary_offset", "summary.statistics"}
    assert want <= kinds, want - kinds
    t.report(capsys, record_property)
    assert t.cases >= 150


def test_flips_inside_compressed_chunks_and_metadata_json(logs, capsys, record_property):
    """Chunk payloads (zstd) and the metadata record's JSON (which has no CRC of its own:
    the data section CRC and the /metadata message must catch it), byte by byte."""
    t, rng = Tally("chunk+metadata"), np.random.default_rng(3)
    for which in ("sim", "multi"):
        blob = logs["logs"][which]["blob"]
        for kind, start, end in logs["logs"][which]["records"]:
            if kind == "chunk":
                n = 12 if which == "sim" else 3
                for pos in rng.integers(start + 9 + 40, end, n):  # past the chunk's fields
                    bad = flip(blob, int(pos), int(rng.integers(8)))
                    check_log(t, logs, which, bad, kind)
                    # the data section CRC made to fit: zstd and the chunk CRC must see it
                    check_log(t, logs, which, recrc(bad), f"{kind}, data CRC refitted")
                crc_at = start + 9 + 24  # uncompressed_crc, after the times and the size
                bad = recrc(flip(blob, crc_at + int(rng.integers(4)), int(rng.integers(8))))
                check_log(t, logs, which, bad, "chunk CRC field, data CRC refitted")
            elif kind == "metadata" and which == "sim":
                body = blob[start:end]
                for key in (b'"appearance_dim"', b'"seed": 7', b'"hz": 10.0', b'"equipped"'):
                    i = body.find(key)
                    if i >= 0:
                        for j in (1, len(key) - 2):
                            bad = flip(blob, start + i + j, 0)
                            check_log(t, logs, which, bad, f"meta {key}")
                            if body[9:21] == b"\x08\x00\x00\x00metadata":
                                # the run's metadata, also the /metadata message: a
                                # forged data CRC must not make it read differently (the
                                # summary record has only the data section CRC)
                                check_log(t, logs, which, recrc(bad), f"meta {key}, refitted")
                for pos in rng.integers(start + 9, end, 10):
                    check_log(t, logs, which, flip(blob, int(pos), int(rng.integers(8))), kind)
    t.report(capsys, record_property)
    assert t.cases >= 40


def test_concatenated_empty_and_foreign_files(logs, capsys, record_property):
    t, rng = Tally("concat+empty"), np.random.default_rng(4)
    sim, multi = logs["logs"]["sim"]["blob"], logs["logs"]["multi"]["blob"]
    cases = {
        "empty": b"",
        "magic only": MAGIC,
        "two magics": MAGIC + MAGIC,
        "sim+sim": sim + sim,
        "sim+multi": sim + multi,
        "sim+half": sim + multi[: len(multi) // 2],
        "half+sim": sim[: len(sim) // 2] + sim,
        "sim+zeros": sim + bytes(64),
        "zeros+sim": bytes(64) + sim,
        "random": rng.integers(0, 256, 4096, dtype=np.uint8).tobytes(),
        "magic+random+magic": MAGIC + rng.integers(0, 256, 512, dtype=np.uint8).tobytes() + MAGIC,
        "text": b"not a log\n" * 20,
    }
    for what, blob in cases.items():
        check_log(t, logs, "sim", blob, what)
    t.report(capsys, record_property)


# ----------------------------------------------------------------------------------
# Dataset split files: the uncompressed (memory-mapped) and the old compressed .npz.


def split_digest(d) -> str:
    h = hashlib.sha256()
    _arrays_digest(h, [a for a in (*d.ego, *d.collab, *d[2:]) if a is not None])
    return h.hexdigest()


SPLIT_READS = {
    "mmap": lambda p: split_digest(data.load_split(p)),
    "ram": lambda p: split_digest(data.load_split(p, mmap=False)),
}


def check_split(t: Tally, root, blob: bytes, ref: str, what: str) -> None:
    t.cases += 1
    path = root / f"split{t.cases}.npz"
    path.write_bytes(blob)
    for name, read in SPLIT_READS.items():
        try:
            got = read(path)
        except data.DataError:
            t.errors += 1
            continue
        except Exception as exc:
            tb = traceback.extract_tb(exc.__traceback__)[-1]
            t.failures.append(f"{what} {name}: {type(exc).__name__}: {exc} at {tb.lineno}")
            continue
        if got == ref:
            t.same += 1
        else:
            t.failures.append(f"{what} {name}: different data")
    path.unlink()


@pytest.mark.filterwarnings("ignore::acoid_jax.data.CompressedSplitWarning")
@pytest.mark.parametrize("fmt", ["stored", "compressed"])
def test_dataset_splits(fmt, tmp_path, capsys, record_property):
    """Cuts at every member boundary and at random, bit flips, overwrites, junk: every
    way of reading a split gives the clean data or a DataError."""
    t, rng = Tally(f"split-{fmt}"), np.random.default_rng(7)
    d = data.synthetic_pairs(6, window=2, slots=3, feat_dim=3, seed=1)
    d = d._replace(ego_pose=rng.normal(size=(6, 4)), col_pose=rng.normal(size=(6, 4)))
    path = tmp_path / "clean.npz"
    data.save_split(path, d)
    if fmt == "compressed":  # the format of the caches built before 2026-12-15
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        np.savez_compressed(path, **arrays)
    blob, ref = path.read_bytes(), split_digest(d)
    check_split(t, tmp_path, blob, ref, "clean")
    assert t.same == 2
    import zipfile

    with zipfile.ZipFile(path) as z:
        bounds = {i.header_offset + k for i in z.infolist() for k in (-1, 0, 1, 30, 40, 120)}
    bounds |= {len(blob) - k for k in (1, 22, 23)}
    for cut in sorted({0, 1, *bounds, *rng.integers(0, len(blob), 25).tolist()}):
        check_split(t, tmp_path, blob[: max(cut, 0)], ref, f"cut at {cut}")
    for pos in rng.integers(0, len(blob), 150):
        check_split(t, tmp_path, flip(blob, int(pos), int(rng.integers(8))), ref, f"flip at {pos}")
    for at in rng.integers(0, len(blob) - 8, 20):
        junk = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
        check_split(t, tmp_path, blob[:at] + junk + blob[at + 8 :], ref, f"overwrite at {at}")
    for what, other in {
        "concatenated": blob + blob,
        "empty": b"",
        "zeros": bytes(len(blob)),
        "text": b"not a split\n" * 20,
    }.items():
        check_split(t, tmp_path, other, ref, what)
    t.report(capsys, record_property)
    assert t.cases >= 200 and t.errors >= 300


# ----------------------------------------------------------------------------------
# Checkpoints.

MODEL = ["--model.in_proj", "8", "--model.width", "8", "--model.heads", "2"]
MODEL += ["--model.layers", "1", "--train.batch", "4"]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    cfg = C.apply_overrides(C.Config(), MODEL)
    params = model.init(jax.random.key(0), cfg.model, 6)
    state = train.make_optimizer(cfg.train).init(params)
    templates = {"params": params, "opt_state": state}
    path = checkpoint.save(root / train.CHECKPOINT, templates, train._meta(cfg, 3, "", 6))
    arrays, meta = checkpoint.read(path)
    return dict(root=root, cfg=cfg, templates=templates, path=path, arrays=arrays, meta=meta)


def check_ckpt(t: Tally, fx, blob: bytes, what: str, templates=None, cfg=None):
    t.cases += 1
    case = fx["root"] / f"case-{t.cases}"
    case.mkdir()
    path = case / train.CHECKPOINT
    path.write_bytes(blob)
    try:
        arrays, meta = checkpoint.read(path)
        trees, meta2 = checkpoint.restore(path, templates or fx["templates"])
        train.check_resume(cfg or fx["cfg"], case, 6)
    except (checkpoint.CheckpointError, C.ConfigError):
        t.errors += 1
        return
    except Exception as exc:
        tb = traceback.extract_tb(exc.__traceback__)[-1]
        t.failures.append(f"{what}: {type(exc).__name__}: {exc} at {tb.filename}:{tb.lineno}")
        return
    same = meta == meta2 == fx["meta"] and arrays.keys() == fx["arrays"].keys()
    same = same and all(
        a.dtype == fx["arrays"][k].dtype and np.array_equal(a, fx["arrays"][k], equal_nan=True)
        for k, a in arrays.items()
    )
    if same:
        t.same += 1
    else:
        t.failures.append(f"{what}: different data")


def test_checkpoints(ckpt, capsys, record_property):
    t, rng = Tally("checkpoint"), np.random.default_rng(5)
    blob = ckpt["path"].read_bytes()
    check_ckpt(t, ckpt, blob, "clean")
    assert t.same == 1
    import zipfile

    with zipfile.ZipFile(ckpt["path"]) as z:
        bounds = sorted({i.header_offset for i in z.infolist()} | {len(blob) - 22})
    for cut in sorted({0, 1, len(blob) - 1, *bounds, *rng.integers(0, len(blob), 25).tolist()}):
        check_ckpt(t, ckpt, blob[:cut], f"cut at {cut}")
    for pos in rng.integers(0, len(blob), 80):
        check_ckpt(t, ckpt, flip(blob, int(pos), int(rng.integers(8))), f"flip at {pos}")
    for at in rng.integers(0, len(blob) - 8, 20):
        junk = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
        check_ckpt(t, ckpt, blob[:at] + junk + blob[at + 8 :], f"overwrite at {at}")
    check_ckpt(t, ckpt, blob + blob, "concatenated")
    check_ckpt(t, ckpt, b"", "empty")
    # wrong shapes: another model size as the template, and a leaf saved with another shape
    other = C.apply_overrides(ckpt["cfg"], ["--model.width", "16"])
    params = model.init(jax.random.key(0), other.model, 6)
    tmpl = {"params": params, "opt_state": train.make_optimizer(other.train).init(params)}
    check_ckpt(t, ckpt, blob, "other model template", templates=tmpl)
    check_ckpt(t, ckpt, blob, "other [model] config", cfg=other)
    bad = jax.tree_util.tree_map(
        lambda a: np.zeros((*np.shape(a), 2), np.float32), ckpt["templates"]
    )
    for name, trees, meta in (
        ("reshaped leaves", bad, ckpt["meta"]),
        ("other feat_dim", ckpt["templates"], {**ckpt["meta"], "feat_dim": 7}),
        ("no step", ckpt["templates"], {k: v for k, v in ckpt["meta"].items() if k != "step"}),
        ("string dtype", {"params": {"x": np.array(["a"])}}, ckpt["meta"]),
    ):
        p = checkpoint.save(ckpt["root"] / f"{name}.npz", trees, meta)
        check_ckpt(t, ckpt, p.read_bytes(), name)
    np.save(ckpt["root"] / "single.npy", np.zeros(3))
    check_ckpt(t, ckpt, (ckpt["root"] / "single.npy").read_bytes(), "a .npy, not an .npz")
    buf = ckpt["root"] / "nometa.npz"
    with open(buf, "wb") as f:
        np.savez(f, **ckpt["arrays"], __meta__=np.frombuffer(b"\xff{not json", np.uint8))
    check_ckpt(t, ckpt, buf.read_bytes(), "meta not JSON")
    with pytest.raises(checkpoint.CheckpointError):
        checkpoint.read(ckpt["root"])  # a folder
    t.report(capsys, record_property)
    assert t.cases >= 130 and t.errors >= 120


# ----------------------------------------------------------------------------------
# TOML configs.

BAD_VALUES = ["-1", "0", '"x"', "1e999", "nan", "[]", "{}", "true", '""', "-0.5", "2"]


def check_toml(t: Tally, root, text: bytes, what: str, overrides=()):
    t.cases += 1
    path = root / f"c{t.cases}.toml"
    path.write_bytes(text)
    try:
        cfg = C.resolve(path, list(overrides))
    except C.ConfigError:
        t.errors += 1
        return
    except Exception as exc:
        t.failures.append(f"{what}: {type(exc).__name__}: {exc}")
        return
    try:  # a config that loads is valid and round-trips
        C.check(cfg)
        back = root / "back.toml"
        back.write_text(C.dumps(cfg))
        assert C.load(back) == cfg
        t.same += 1
    except Exception as exc:
        t.failures.append(f"{what}: loaded but {type(exc).__name__}: {exc}")


def test_toml_configs(tmp_path, capsys, record_property):
    t, rng = Tally("toml"), np.random.default_rng(6)
    text = C.dumps(C.apply_overrides(C.Config(), MODEL)).encode()
    check_toml(t, tmp_path, text, "clean")
    assert t.same == 1
    lines = text.decode().splitlines()
    keys = [i for i, ln in enumerate(lines) if " = " in ln]
    for i in keys:  # every key, a few hostile values each
        for v in rng.choice(BAD_VALUES, 3, replace=False):
            k = lines[i].split(" = ")[0]
            edited = lines[:i] + [f"{k} = {v}"] + lines[i + 1 :]
            check_toml(t, tmp_path, "\n".join(edited).encode(), f"{k} = {v}")
    for pos in rng.integers(0, len(text), 60):
        check_toml(t, tmp_path, flip(text, int(pos), int(rng.integers(8))), f"flip at {pos}")
    for cut in rng.integers(0, len(text), 20):
        check_toml(t, tmp_path, text[:cut], f"cut at {cut}")
    for _ in range(10):
        i = int(rng.integers(len(lines)))
        check_toml(t, tmp_path, "\n".join(lines + [lines[i]]).encode(), f"repeat {lines[i]}")
    check_toml(t, tmp_path, rng.integers(0, 256, 300, dtype=np.uint8).tobytes(), "binary")
    check_toml(t, tmp_path, b"", "empty")
    for over in (["--sim.hz", "0"], ["--sharing.budget", "40"], ["--data.slots", "2"]):
        check_toml(t, tmp_path, text, " ".join(over), overrides=over)
    t.report(capsys, record_property)
    assert t.cases >= 200
