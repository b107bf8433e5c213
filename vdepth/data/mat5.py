"""A reader of MATLAB 5 (``-v6`` / ``-v7``) MAT-files holding numeric arrays, with no dependency but numpy and zlib.

Enough of the format for Make3D's laser depth (:mod:`vdepth.data.make3d`) and other plain numeric
files; ``scipy.io.loadmat`` reads the same arrays (``tests/test_make3d.py`` checks the two agree when
scipy is installed). The layout, from MathWorks' "MAT-File Format" document:

- a 128-byte header: 116 bytes of text (``MATLAB 5.0 MAT-file, ...``), 8 bytes of subsystem offset,
  a 2-byte version (0x0100) and the 2-byte endian indicator, read as ``b"IM"`` in a little-endian file
  and ``b"MI"`` in a big-endian one;
- then data elements, each an 8-byte tag (uint32 type, uint32 byte count) and its data, padded to 8
  bytes. A *small* element packs byte count (upper 16 bits), type (lower 16) and up to 4 bytes of data
  into the 8 bytes. ``miCOMPRESSED`` (15) elements hold one zlib-compressed element (not padded);
- a variable is an ``miMATRIX`` (14) element: array flags (``miUINT32`` x 2: class in the low byte of
  the first, bit 0x0800 complex, 0x0200 logical), dimensions (``miINT32``), name (``miINT8``), the real
  part and, when complex, the imaginary part. The parts are stored column-major and may use a smaller
  storage type than the class (MATLAB writes a double array of small integers as ``miUINT8``); they are
  converted to the class's type.

Numeric classes (double, single, int8 .. uint64), logical and complex are read; cell, struct, object,
char and sparse variables raise :class:`Mat5Error` when asked for (``names=None`` asks for all).
MAT 7.3 files are HDF5 and MAT 4 files have no text header: both are rejected with a clear error.
"""
from __future__ import annotations

import os
import zlib
from pathlib import Path

import numpy as np

from ..errors import DataError

__all__ = ["Mat5Error", "read_mat5"]

MI_MATRIX, MI_COMPRESSED = 14, 15
# data element types -> numpy type (endianness added when reading)
_MI_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 9: "f8", 12: "i8", 13: "u8"}
# array classes -> numpy type of the values
_MX_NUMERIC = {6: "f8", 7: "f4", 8: "i1", 9: "u1", 10: "i2", 11: "u2", 12: "i4", 13: "u4", 14: "i8", 15: "u8"}
_MX_NAMES = {1: "cell", 2: "struct", 3: "object", 4: "char", 5: "sparse"}
_COMPLEX, _LOGICAL = 0x0800, 0x0200


class Mat5Error(DataError):
    """A MAT-file that is not MATLAB 5 format, is truncated, or holds a variable this reader does not handle."""


class _Reader:
    def __init__(self, data: bytes, endian: str, where: str):
        self.data, self.endian, self.where = data, endian, where

    def tag(self, pos: int) -> tuple[int, int, int, int]:
        """``(type, nbytes, data start, next element)`` of the element at ``pos``."""
        if pos + 8 > len(self.data):
            raise Mat5Error(f"{self.where}: truncated element tag at byte {pos}")
        first, second = np.frombuffer(self.data, dtype=self.endian + "u4", count=2, offset=pos)
        first, second = int(first), int(second)
        if first >> 16:  # small data element: nbytes and type in one word, data in the next 4 bytes
            return first & 0xFFFF, first >> 16, pos + 4, pos + 8
        start = pos + 8
        if start + second > len(self.data):
            raise Mat5Error(f"{self.where}: element at byte {pos} claims {second} bytes, the file has "
                            f"{len(self.data) - start} left (truncated?)")
        end = start + second
        return first, second, start, end if first == MI_COMPRESSED else end + (-second) % 8

    def values(self, pos: int, what: str) -> tuple[np.ndarray, int]:
        mi, n, start, nxt = self.tag(pos)
        if mi not in _MI_TYPES:
            raise Mat5Error(f"{self.where}: {what} has data type {mi}, expected a numeric type {sorted(_MI_TYPES)}")
        dtype = np.dtype(self.endian + _MI_TYPES[mi])
        if n % dtype.itemsize:
            raise Mat5Error(f"{self.where}: {what} holds {n} bytes, not a multiple of {dtype.itemsize}")
        return np.frombuffer(self.data, dtype=dtype, count=n // dtype.itemsize, offset=start), nxt


def _matrix(r: _Reader, start: int, end: int, want) -> tuple[str, np.ndarray | None]:
    """``(name, array)`` of the ``miMATRIX`` body ``[start, end)``; array None when ``want(name)`` is false."""
    flags, pos = r.values(start, "array flags")
    dims, pos = r.values(pos, "dimensions")
    name_bytes, pos = r.values(pos, "array name")
    name = name_bytes.astype(np.uint8).tobytes().decode("ascii", errors="replace")
    if not want(name):
        return name, None
    cls, bits = int(flags[0]) & 0xFF, int(flags[0])
    if cls not in _MX_NUMERIC:
        kind = _MX_NAMES.get(cls, f"class {cls}")
        raise Mat5Error(f"{r.where}: variable {name!r} is a {kind} array; this reader handles numeric arrays only")
    shape = tuple(int(d) for d in dims)
    real, pos = r.values(pos, f"real part of {name!r}")
    out = real.astype(_MX_NUMERIC[cls])
    if bits & _COMPLEX:
        imag, pos = r.values(pos, f"imaginary part of {name!r}")
        out = out + 1j * imag.astype(_MX_NUMERIC[cls])
    if bits & _LOGICAL:
        out = out.astype(bool)
    if out.size != int(np.prod(shape)):
        raise Mat5Error(f"{r.where}: variable {name!r} has {out.size} values for dimensions {shape}")
    return name, out.reshape(shape, order="F")


def read_mat5(path: str | os.PathLike, names=None) -> dict[str, np.ndarray]:
    """``{variable name: array}`` of a MATLAB 5 MAT-file (see the module docstring).

    ``names``: read only these variables (others are skipped unparsed); a requested name that is
    absent raises :class:`Mat5Error` listing those present. Arrays keep MATLAB's shape (at least 2-D)
    in numpy's default order and the type of their MATLAB class, as ``scipy.io.loadmat(path,
    mat_dtype=True)`` returns them (scipy's default keeps the storage type instead, e.g. uint8 for a
    double array stored as ``miUINT8``); logical arrays come back as bool (scipy: uint8).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: MAT-file not found")
    data = path.read_bytes()
    if len(data) < 128:
        raise Mat5Error(f"{path}: {len(data)} bytes, shorter than a MAT-file's 128-byte header")
    text = data[:116].decode("ascii", errors="replace")
    if text.startswith("MATLAB 7.3") or data[:4] == b"\x89HDF":
        raise Mat5Error(f"{path}: a MAT 7.3 (HDF5) file; save it with -v7 or -v6, or read it with h5py")
    endian = {b"IM": "<", b"MI": ">"}.get(data[126:128])
    if not text.startswith("MATLAB 5.0 MAT-file") and endian is None:
        raise Mat5Error(f"{path}: no MATLAB 5 header (expected 'MATLAB 5.0 MAT-file' text and an IM/MI endian mark)")
    if endian is None:
        raise Mat5Error(f"{path}: endian indicator is {data[126:128]!r}, expected b'IM' or b'MI'")
    wanted = None if names is None else {names} if isinstance(names, str) else set(names)
    want = (lambda n: True) if wanted is None else (lambda n: n in wanted)
    file_reader = _Reader(data, endian, str(path))
    out, seen, pos = {}, [], 128
    while pos < len(data):
        mi, n, start, nxt = file_reader.tag(pos)
        reader, body = file_reader, (start, start + n)
        if mi == MI_COMPRESSED:
            try:
                inner = zlib.decompress(data[start:start + n])
            except zlib.error as e:
                raise Mat5Error(f"{path}: compressed element at byte {pos} does not decompress ({e})") from None
            reader = _Reader(inner, endian, f"{path} (compressed element at byte {pos})")
            mi, n, s, _ = reader.tag(0)
            body = (s, s + n)
        if mi == MI_MATRIX and n:
            name, array = _matrix(reader, *body, want)
            seen.append(name)
            if array is not None:
                out[name] = array
        pos = nxt
    if wanted is not None and wanted - set(out):
        raise Mat5Error(f"{path}: no variable {sorted(wanted - set(out))}; the file holds {seen}")
    return out
