"""Uncompressed .npz archives: written member by member, read back as memory maps.

An .npz is a zip of .npy files. Written with ZIP_STORED (what ``np.savez`` does, not
``np.savez_compressed``), a member's array bytes lie contiguous in the file, at

    header_offset + 30 + len(name) + len(extra)   (the zip local file header)
                  + the .npy header               (magic, version, dict; padded to 64)

so ``np.memmap`` can map them, and indexing rows reads only those rows' pages. Our
writer pads the local header (an extra field, as Android's zipalign does) so that every
array starts at a multiple of 64 bytes: the maps are aligned like arrays in RAM.
``np.load(..., mmap_mode="r")`` ignores mmap_mode for an .npz; :func:`read` does not.
The file stays an ordinary .npz: ``np.load`` reads it as before.

* :func:`write` -- an uncompressed .npz, atomically (temporary file, then rename).
* :func:`read` -- {name: array}: every stored member memory-mapped read-only, every
  compressed one read into RAM (old ``savez_compressed`` archives load as before).
  ``verify`` checks each mapped member's CRC-32 by streaming it once in 8 MiB chunks
  (the check ``np.load`` makes), so a damaged file fails here instead of giving
  silently different rows later; the pages pass through the page cache, not the RSS.
* :func:`copy_stored` -- rewrite an archive with every member stored, streaming
  (memory bounded by the chunk, CRCs checked while reading).

* :func:`warn_in_ram` -- an :class:`InRamWarning` for an archive that was read into RAM,
  naming the command that makes it mappable (the caller knows which).

Every problem raises :class:`NpzError` (a ValueError); callers add the file's role.
"""

from __future__ import annotations

import functools
import math
import os
import shutil
import struct
import time
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.lib.format import write_array

CHUNK = 8 << 20  # bytes streamed at a time (verify, copy)
ALIGN = 64  # bytes: where each member's data starts in the file
_PAD_ID = 0xD935  # the zip extra-field id of alignment padding (Android's zipalign)
_LOCAL = b"PK\x03\x04"  # signature of a zip local file header (30 bytes)


class NpzError(ValueError):
    """An archive that is not a readable .npz of plain arrays."""


class InRamWarning(UserWarning):
    """An archive with compressed members: read into RAM, not memory-mapped."""


def warn_in_ram(path, nbytes: int, fix: str) -> None:
    """Warn that the archive at `path` was read into RAM (`nbytes` of arrays); `fix`: the
    command that rewrites it mappable. The caller's caller is named as the place."""
    warnings.warn(
        f"{path} is compressed (a cache built before 2026-12-15), so it was read into RAM "
        f"({nbytes / 1e6:.0f} MB); rewrite it once to memory-map it: {fix}",
        InRamWarning,
        stacklevel=3,
    )


def write(path: str | Path, arrays: Mapping[str, np.ndarray]) -> None:
    """`arrays` as an uncompressed .npz at `path` (ZIP_STORED, zip64, no pickles, each
    array's data 64-byte aligned in the file), through a temporary file renamed when
    complete. Arrays may be memory maps: they are written in chunks, never copied whole."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as fh, zipfile.ZipFile(fh, "w", allowZip64=True) as z:
            for name, a in arrays.items():
                a = np.asanyarray(a)
                _add(z, fh, f"{name}.npy", lambda f, a=a: write_array(f, a, allow_pickle=False))
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def is_stored(path: str | Path) -> bool:
    """Whether every member of the archive at `path` is uncompressed (mappable)."""
    with zipfile.ZipFile(path) as z:
        return all(i.compress_type == zipfile.ZIP_STORED for i in z.infolist())


def copy_stored(src: str | Path, dst: str | Path) -> None:
    """The archive `src` rewritten at `dst` with every member stored and aligned, byte
    for byte the same .npy members (streamed; the source CRCs checked on the way)."""
    dst = Path(dst)
    tmp = dst.with_name(dst.name + ".tmp")
    try:
        with zipfile.ZipFile(src) as zin, open(tmp, "wb") as fh:
            with zipfile.ZipFile(fh, "w", allowZip64=True) as zout:
                for info in zin.infolist():
                    with zin.open(info) as fin:
                        copy = functools.partial(shutil.copyfileobj, fin, length=CHUNK)
                        _add(zout, fh, info.filename, copy)
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        tmp.unlink(missing_ok=True)
        raise NpzError(f"cannot copy {src}: {err}") from None
    os.replace(tmp, dst)


def _add(z: zipfile.ZipFile, fh, name: str, fill) -> None:
    """Member `name` of `z` (writing to the open file `fh`), stored, its bytes written by
    `fill(stream)` starting at a multiple of ALIGN in the file: the local header carries
    a padding extra field (id 0xD935, as Android's zipalign pads), the central directory
    none. numpy pads .npy headers to 64 bytes, so the array data is aligned too."""
    info = zipfile.ZipInfo(name, date_time=time.localtime()[:6])
    info.compress_type = zipfile.ZIP_STORED
    # local header: 30 bytes, the name, our pad record (4 + pad), zipfile's zip64 record (20)
    pad = -(fh.tell() + 30 + len(name.encode()) + 4 + 20) % ALIGN
    info.extra = struct.pack("<HH", _PAD_ID, pad) + bytes(pad)
    with z.open(info, "w", force_zip64=True) as f:
        fill(f)
    info.extra = b""  # written into the local header; the central directory needs none


def check_directory(z: zipfile.ZipFile) -> None:
    """NpzError if a central-directory entry could have swallowed others: numpy and
    :func:`write` give no member a comment and at most a zip64 extra field (28 bytes),
    so a longer one is a damaged length field hiding the entries after it."""
    for info in z.infolist():
        if info.comment or len(info.extra) > 28:
            raise NpzError(f"member {info.filename!r}: damaged central directory entry")


def read(path: str | Path, *, verify: bool = True) -> dict[str, np.ndarray]:
    """{member name without .npy: array} of the .npz at `path`: stored members as
    read-only memory maps, compressed ones in RAM. NpzError on anything malformed."""
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as z, open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            check_directory(z)
            for info in z.infolist():
                if not info.filename.endswith(".npy"):
                    raise NpzError(f"member {info.filename!r} is not an .npy array")
                key = info.filename[: -len(".npy")]
                if key in out:
                    raise NpzError(f"member {info.filename!r} appears twice")
                if info.compress_type != zipfile.ZIP_STORED:  # read whole, as np.load
                    with z.open(info) as m:
                        out[key] = np.lib.format.read_array(m, allow_pickle=False)
                    continue
                if verify:  # zipfile checks the CRC when the member's end is read
                    with z.open(info) as m:
                        while m.read(CHUNK):
                            pass
                out[key] = _map(f, info, size)
    except NpzError:
        raise
    except Exception as err:  # zipfile, zlib, struct, the .npy header: all mean malformed
        raise NpzError(f"{type(err).__name__}: {err}") from None
    return out


def _map(f, info: zipfile.ZipInfo, size: int) -> np.ndarray:
    """The stored member `info` of the open archive `f` (`size` bytes) as a memory map."""
    f.seek(info.header_offset)
    head = f.read(30)
    if len(head) != 30 or head[:4] != _LOCAL:
        raise NpzError(f"member {info.filename!r}: no local header at {info.header_offset}")
    n_name, n_extra = struct.unpack("<HH", head[26:30])
    start = info.header_offset + 30 + n_name + n_extra
    f.seek(start)
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise NpzError(f"member {info.filename!r}: .npy version {version} not mappable")
    if dtype.hasobject:
        raise NpzError(f"member {info.filename!r}: object arrays are not allowed")
    offset = f.tell()
    nbytes = dtype.itemsize * math.prod(shape)
    if info.compress_size != info.file_size or offset - start + nbytes != info.file_size:
        raise NpzError(f"member {info.filename!r}: its size does not match its header")
    if offset + nbytes > size:
        raise NpzError(f"member {info.filename!r}: truncated ({offset + nbytes} > {size} bytes)")
    order = "F" if fortran else "C"
    if nbytes == 0:  # mmap cannot map zero bytes
        return np.empty(shape, dtype, order=order)
    return np.memmap(f, dtype=dtype, mode="r", offset=offset, shape=shape, order=order)
