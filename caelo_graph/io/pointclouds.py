"""Fast numpy readers of ``.pcd`` and ``.ply`` scan files, with Open3D's readers as the fallback.

:func:`read_point_cloud` reads one file into :class:`PointColumns`: x, y, z and, where present,
intensity, ring and per-point time. The numpy fast path (:func:`read_pcd_fast`,
:func:`read_ply_fast`) covers binary, ascii and LZF-compressed PCD and binary and ascii PLY;
what it leaves (a vertex list property, odd ascii text) goes to Open3D (:func:`read_open3d`).
Both paths give the same numbers on Open3D's files (tests/test_pointclouds.py).

On either path the header is checked first: a malformed one, or one claiming more points than
the file's size holds (binary: the records; ascii: two bytes a value; LZF: 1/88 of the records),
is a one-line :class:`DatasetError` before anything is allocated. Speed against Open3D:
docs/design/io.md.
"""

from __future__ import annotations

import functools
import io
import logging
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph.errors import DatasetError
from caelo_graph.frontend.deskew import SPLIT_TIME_FIELDS, TIME_FIELDS, time_from_fields

log = logging.getLogger(__name__)

INTENSITY_FIELDS = ("intensity", "reflectance", "reflectivity", "scalar_intensity", "i")
RING_FIELDS = ("ring", "channel", "line")

# PCD (TYPE, SIZE) and PLY type names -> numpy kinds (byte order added by the reader).
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
              "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
              "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}
_MAX_HEADER = 1 << 16  # bytes; a longer "header" is not one


@dataclass(frozen=True)
class PointColumns:
    """One scan file's points, the same from either reader.

    xyzi: (N, 4): x, y, z (metres, sensor frame) and intensity; rows as stored, non-finite ones
        included (the caller drops them). x, y, z: the fields ``x``, ``y``, ``z`` (first element
        where COUNT > 1), as stored (ascii text rounded to the field's declared type, as Open3D
        does). Intensity: the first of :data:`INTENSITY_FIELDS` present, first element, **as
        recorded** (an integer field is not rescaled: a ``uint8`` 255 reads 255.0); 0 without one.
        float32 where all four are float32 or 8-/16-bit integer fields (exact: half the bytes to
        write and read again), else float64.
    ring: (N,) int32, the first of :data:`RING_FIELDS` present (the driver's beam id, not a ring
        row: :func:`caelo_graph.frontend.projection.pixel_of` maps it), or None without one.
    has_intensity: whether the file has an intensity field.
    reader: ``"numpy"`` (the fast path) or ``"open3d"`` (the fallback).
    time: (N,) float32 seconds from the earliest point, or None without a time field
        (:func:`caelo_graph.frontend.deskew.time_from_fields`).
    """

    xyzi: np.ndarray
    ring: np.ndarray | None
    has_intensity: bool
    reader: str
    time: np.ndarray | None = None


class _Unsupported(Exception):
    """A variant the fast path leaves to Open3D (never leaves this module)."""


def _first(names: Any, candidates: tuple[str, ...]) -> str | None:
    return next((c for c in candidates if c in names), None)


def _exact_in_float32(dtype: np.dtype) -> bool:
    """Whether every value of ``dtype`` is a float32 (float32, 8- and 16-bit integers)."""
    return dtype == np.float32 or (dtype.kind in "iu" and dtype.itemsize <= 2)


def _columns(get: Callable[[str], np.ndarray], names: Any, n: int, reader: str) -> PointColumns:
    """PointColumns from a column getter: ``get(name)`` is field ``name``'s (N,) or (N, C) values."""
    if not {"x", "y", "z"} <= set(names):
        raise _Unsupported("no x, y, z fields")

    def first_col(name: str) -> np.ndarray:
        col = get(name)
        return col if col.ndim == 1 else col.reshape(n, -1)[:, 0]

    inten = _first(names, INTENSITY_FIELDS)
    cols = [first_col(c) for c in ("x", "y", "z", inten) if c is not None]
    out = np.zeros((n, 4), np.float32 if all(_exact_in_float32(c.dtype) for c in cols) else np.float64)
    for k, col in enumerate(cols):
        out[:, k] = col
    ring_name = _first(names, RING_FIELDS)
    with np.errstate(invalid="ignore"):  # a NaN ring (of a NaN padding point) casts to anything
        ring = None if ring_name is None else first_col(ring_name).astype(np.int32)
    return PointColumns(out, ring, inten is not None, reader, time_from_fields(first_col, names))


def _nonempty_bytes(path: str | os.PathLike, blob: bytes | None) -> bytes:
    """``blob``, or the file's bytes when None; an empty file is left to Open3D (0 points)."""
    blob = Path(path).read_bytes() if blob is None else blob
    if not blob:
        raise _Unsupported("empty file")
    return blob


def _header_lines(blob: bytes, last: Callable[[str], bool]) -> tuple[list[str], int]:
    """The header lines of ``blob`` up to and including the first for which ``last(line)`` holds,
    and the byte offset just after it."""
    lines: list[str] = []
    pos = 0
    while pos < min(len(blob), _MAX_HEADER):
        end = blob.find(b"\n", pos)
        if end < 0:
            break
        try:
            line = blob[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise _Unsupported("binary bytes in the header") from None
        pos = end + 1
        lines.append(line)
        if last(line):
            return lines, pos
    raise _Unsupported("no end of header")


def _ascii_values(text: bytes, n_lines: int, per_line: int, skip: int = 0) -> np.ndarray:
    """Lines ``skip`` .. ``skip + n_lines`` of ``text``, whitespace-separated numbers, as an
    (n_lines, per_line) float64 array (``np.loadtxt``: decimal text to float64, correctly rounded)."""
    if n_lines == 0:
        return np.zeros((0, per_line), np.float64)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            values = np.loadtxt(io.BytesIO(text), dtype=np.float64, comments=None, skiprows=skip,
                                max_rows=n_lines, ndmin=2)
    except (ValueError, UserWarning) as err:
        raise _Unsupported(f"ascii data ({err})") from None
    if values.shape != (n_lines, per_line):
        raise _Unsupported(f"ascii data of shape {values.shape}, expected {(n_lines, per_line)}")
    return values


def _ascii_get(values: np.ndarray, start: dict[str, int], kinds: dict[str, np.dtype]) -> Callable[[str], np.ndarray]:
    """Column getter of a parsed ascii table: field values rounded to the field's declared type
    first (as Open3D stores them), so that both readers give the same numbers."""

    def get(name: str) -> np.ndarray:
        t = kinds[name]
        a, b = start[name], start[name] + (t.shape[0] if t.shape else 1)
        base = t.base if t.shape else t
        col = values[:, a:b] if b - a > 1 else values[:, a]
        if base.kind in "iu":
            with np.errstate(invalid="ignore"):
                return np.nan_to_num(col).astype(base)
        return col.astype(base)

    return get


# -- PCD ---------------------------------------------------------------------------------------
def _pcd_header(blob: bytes) -> tuple[dict[str, list[str]], int]:
    lines, data_at = _header_lines(blob, lambda ln: ln.upper().startswith("DATA"))
    head: dict[str, list[str]] = {}
    for line in lines:
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        head[key.upper()] = vals
    return head, data_at


@dataclass(frozen=True)
class _PcdLayout:
    """A PCD header, checked: field names, numpy kinds (little-endian), COUNTs, points, DATA mode."""

    names: list[str]
    kinds: list[np.dtype]
    counts: list[int]
    n: int
    mode: str
    data_at: int

    def claimed_bytes(self) -> int:
        """The fewest data bytes the header's points need: ``n`` records for ``binary``; for
        ``ascii`` two bytes a value (a digit and a separator); for ``binary_compressed`` 8 bytes
        of sizes and 1/88 of the records (LZF's best: a 3-byte back reference gives 264 bytes)."""
        record = sum(k.itemsize * c for k, c in zip(self.kinds, self.counts))
        if self.mode == "ascii":
            return max(2 * self.n * sum(self.counts) - 1, 0)
        if self.mode == "binary_compressed":
            return 8 + -(-self.n * record // 88)
        return self.n * record


def _pcd_layout(path: str | os.PathLike, blob: bytes, size: int | None = None) -> _PcdLayout:
    """The checked header of a PCD file's bytes (``blob``: the file, or its first bytes and
    ``size`` its length); a one-line :class:`DatasetError` for a header that is malformed or claims
    more data than the file holds (before anything is allocated)."""
    try:
        head, data_at = _pcd_header(blob)
    except _Unsupported as why:
        raise DatasetError(f"{path}: not a PCD file ({why})") from None
    names = head.get("FIELDS", [])
    sizes, types = head.get("SIZE", []), head.get("TYPE", [])
    counts = head.get("COUNT", ["1"] * len(names))
    if not names or not (len(sizes) == len(types) == len(counts) == len(names)):
        raise DatasetError(f"{path}: PCD header's FIELDS, SIZE, TYPE and COUNT disagree")
    try:
        width, height = int(head["WIDTH"][0]), int(head.get("HEIGHT", ["1"])[0])
        n = int(head["POINTS"][0]) if "POINTS" in head else width * height
        counts_i = [int(c) for c in counts]
        sizes_i = [int(s) for s in sizes]
    except (KeyError, ValueError, IndexError):
        raise DatasetError(f"{path}: PCD header has a bad WIDTH, HEIGHT, POINTS, SIZE or COUNT") from None
    if n < 0 or min(counts_i) < 1:
        raise DatasetError(f"{path}: PCD header claims a negative point count or a COUNT < 1")
    bad = next(((t, s) for t, s in zip(types, sizes_i) if (t.upper(), s) not in _PCD_TYPES), None)
    if bad is not None:
        raise DatasetError(f"{path}: PCD field of TYPE {bad[0]} SIZE {bad[1]} is not a PCD type")
    mode = head["DATA"][0].lower() if head.get("DATA") else ""
    if mode not in ("binary", "ascii", "binary_compressed"):
        raise DatasetError(f"{path}: PCD DATA '{mode}' is not binary, ascii or binary_compressed")
    kinds = [np.dtype("<" + _PCD_TYPES[(t.upper(), s)]) for t, s in zip(types, sizes_i)]
    layout = _PcdLayout(names, kinds, counts_i, n, mode, data_at)
    _check_claim(path, n, layout.claimed_bytes(), (len(blob) if size is None else size) - data_at)
    return layout


def _check_claim(path: str | os.PathLike, n: int, needed: int, available: int) -> None:
    """A header claiming ``n`` points that need ``needed`` bytes when the file holds ``available``
    after its header: a one-line :class:`DatasetError` (nothing of that size is allocated)."""
    if needed > available:
        raise DatasetError(f"{path}: header claims {n} points (at least {needed} bytes) "
                           f"but the file holds {max(available, 0)} bytes of data")


def read_pcd_fast(path: str | os.PathLike, blob: bytes | None = None) -> PointColumns:
    """A ``.pcd`` file through numpy; raises ``_Unsupported`` for what it leaves to Open3D and
    :class:`DatasetError` for a malformed header or one that claims more points than the file
    holds. ``blob``: the file's bytes, if already read.

    Covers PCD v0.5-0.7: ``DATA binary`` (little-endian, packed records), ``DATA ascii`` and
    ``DATA binary_compressed`` (LZF, decoded by a numba kernel; without numba, or with a ``_``
    padding field, Open3D reads it); fields of TYPE F (4, 8 bytes), I and U (1, 2, 4, 8 bytes),
    any COUNT, ``_`` padding fields. VIEWPOINT is ignored, as Open3D does.
    """
    blob = _nonempty_bytes(path, blob)
    layout = _pcd_layout(path, blob)
    n, mode, data_at = layout.n, layout.mode, layout.data_at
    names = layout.names
    fields: dict[str, np.dtype] = {}
    offsets: dict[str, int] = {}
    start: dict[str, int] = {}
    offset = column = 0
    for name, kind, count in zip(names, layout.kinds, layout.counts):
        fmt = kind if count == 1 else np.dtype((kind, (count,)))
        if name != "_" and name not in fields:  # "_": padding; a repeated name: the first wins
            fields[name], offsets[name], start[name] = fmt, offset, column
        offset += fmt.itemsize
        column += count
    if mode == "binary":
        rec = np.dtype({"names": list(fields), "formats": list(fields.values()),
                        "offsets": list(offsets.values()), "itemsize": offset})
        pts = np.frombuffer(blob, rec, count=n, offset=data_at)
        return _columns(lambda c: pts[c], fields, n, "numpy")
    if mode == "ascii":
        values = _ascii_values(blob[data_at:], n, column)
        return _columns(_ascii_get(values, start, fields), fields, n, "numpy")
    if "_" in names or len(fields) != len(names):
        raise _Unsupported("padding fields in a compressed PCD")
    raw = _lzf_payload(blob, data_at, n * offset)
    parts: dict[str, np.ndarray] = {}
    at = 0
    for name, fmt in fields.items():  # the fields one after the other, n records each
        base, count = (fmt.base, fmt.shape[0]) if fmt.shape else (fmt, 1)
        parts[name] = np.frombuffer(raw, base, count=n * count, offset=at).reshape((n, count) if fmt.shape else n)
        at += n * fmt.itemsize
    return _columns(lambda c: parts[c], fields, n, "numpy")


def _lzf_decompress(src: np.ndarray, out: np.ndarray) -> int:
    """LZF (liblzf's ``lzf_decompress``) of ``src`` (uint8) into ``out`` (uint8): the number of
    bytes written, or -1 for a corrupt stream. Control byte c < 32: c + 1 literal bytes follow;
    else a back reference of length (c >> 5) + 2 (7: plus the next byte) at distance
    ((c & 31) << 8) + next byte + 1."""
    i = 0
    o = 0
    n = src.shape[0]
    m = out.shape[0]
    while i < n:
        ctrl = np.int64(src[i])
        i += 1
        if ctrl < 32:
            length = ctrl + 1
            if i + length > n or o + length > m:
                return -1
            for k in range(length):
                out[o + k] = src[i + k]
            i += length
            o += length
        else:
            length = ctrl >> 5
            ref = o - ((ctrl & 31) << 8) - 1
            if length == 7:
                if i >= n:
                    return -1
                length += np.int64(src[i])
                i += 1
            if i >= n:
                return -1
            ref -= np.int64(src[i])
            i += 1
            length += 2
            if ref < 0 or o + length > m:
                return -1
            for k in range(length):  # byte by byte: the source may overlap the output
                out[o + k] = out[ref + k]
            o += length
    return o


@functools.cache
def _lzf_kernel() -> Callable[[np.ndarray, np.ndarray], int] | None:
    """:func:`_lzf_decompress` compiled by numba (``CAELO_GRAPH_NUMBA`` honoured), else None."""
    from caelo_graph.kernels import enabled

    if not enabled():
        return None
    import numba

    try:
        return numba.njit(nogil=True, cache=True)(_lzf_decompress)
    except RuntimeError:  # no cache folder: compile per process
        return numba.njit(nogil=True)(_lzf_decompress)


def _lzf_payload(blob: bytes, at: int, expected: int) -> np.ndarray:
    """The decompressed data of a binary_compressed PCD: uint32 compressed and uncompressed sizes,
    then the LZF stream; (uncompressed size,) uint8."""
    kernel = _lzf_kernel()
    if kernel is None:
        raise _Unsupported("no numba for LZF")
    if len(blob) < at + 8:
        raise _Unsupported("truncated compressed header")
    sizes = np.frombuffer(blob, "<u4", count=2, offset=at)
    packed, unpacked = int(sizes[0]), int(sizes[1])
    if unpacked != expected or len(blob) < at + 8 + packed:
        raise _Unsupported("compressed sizes disagree with the header")
    out = np.empty(unpacked, np.uint8)
    if unpacked and kernel(np.frombuffer(blob, np.uint8, count=packed, offset=at + 8), out) != unpacked:
        raise _Unsupported("corrupt LZF stream")
    return out


# -- PLY ---------------------------------------------------------------------------------------
_Element = tuple[str, int, list[tuple[str, str]]]  # name, count, [(type, name)]; a list: ("list <count type> ...", name)


def _ply_layout(path: str | os.PathLike, blob: bytes, size: int | None = None) -> tuple[str, list[_Element], int]:
    """``(format, elements, data offset)`` of a PLY file's bytes (``blob`` and ``size`` as for
    :func:`_pcd_layout`); a one-line :class:`DatasetError`
    for a malformed header or one whose elements need more bytes than the file holds (one byte a
    property, and a list's count, in binary; two in ascii: a digit and a separator)."""
    if not blob.startswith(b"ply"):
        raise DatasetError(f"{path}: not a PLY file (no 'ply' magic)")
    try:
        lines, data_at = _header_lines(blob, lambda ln: ln == "end_header")
    except _Unsupported as why:
        raise DatasetError(f"{path}: not a PLY file ({why})") from None
    fmt = ""
    elements: list[_Element] = []
    for line in lines[1:-1]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            if not words[2].isdigit():
                raise DatasetError(f"{path}: PLY element '{words[1]}' has a bad count '{words[2][:20]}'")
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements and len(words) >= 3:
            kind = " ".join(words[1:-1])
            types = words[2:-1] if words[1] == "list" else [kind]
            if (words[1] == "list" and len(types) != 2) or any(t not in _PLY_TYPES for t in types):
                raise DatasetError(f"{path}: PLY property line '{line[:80]}' has an unknown type")
            elements[-1][2].append((kind, words[-1]))
        else:
            raise DatasetError(f"{path}: PLY header line '{line[:80]}' is not a PLY header line")
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise DatasetError(f"{path}: PLY format '{fmt}' is not ascii or binary")

    def fewest_bytes(prop_type: str) -> int:
        if fmt == "ascii":
            return 2
        return np.dtype(_PLY_TYPES[prop_type.split()[1] if prop_type.startswith("list") else prop_type]).itemsize

    needed = sum(count * sum(fewest_bytes(t) for t, _ in props) for _, count, props in elements)
    points = next((count for name, count, _ in elements if name == "vertex"), 0)
    available = (len(blob) if size is None else size) - data_at
    _check_claim(path, points, needed - (fmt == "ascii" and needed > 0), available)
    return fmt, elements, data_at


def read_ply_fast(path: str | os.PathLike, blob: bytes | None = None) -> PointColumns:
    """A ``.ply`` file through numpy, as :func:`read_pcd_fast` reads a ``.pcd`` one.

    Covers ``binary_little_endian``, ``binary_big_endian`` and ``ascii`` vertex elements with
    scalar properties of any PLY type (``char`` .. ``double`` and ``int8`` .. ``float64``);
    elements after the vertices are ignored, fixed-size elements before them are skipped.
    """
    blob = _nonempty_bytes(path, blob)
    fmt, elements, data_at = _ply_layout(path, blob)
    order = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "="}[fmt]
    vertex = next((k for k, e in enumerate(elements) if e[0] == "vertex"), None)
    if vertex is None:
        raise DatasetError(f"{path}: PLY file without a vertex element")

    def record(props: list[tuple[str, str]]) -> np.dtype:
        if any(t.startswith("list") for t, _ in props):
            raise _Unsupported("list property")
        names = [p for _, p in props]
        if len(set(names)) != len(names):
            raise _Unsupported("repeated property name")
        bo = "<" if order == "=" else order
        return np.dtype([(p, bo + _PLY_TYPES[t]) for t, p in props])

    _, n, props = elements[vertex]
    rec = record(props)
    if order == "=":
        skip = sum(e[1] for e in elements[:vertex])  # the lines of the elements before the vertices
        values = _ascii_values(blob[data_at:], n, len(props), skip)
        kinds = {p: rec.fields[p][0] for p in rec.names}
        return _columns(_ascii_get(values, {p: k for k, p in enumerate(rec.names)}, kinds), rec.names, n, "numpy")
    at = data_at + sum(e[1] * record(e[2]).itemsize for e in elements[:vertex])
    if len(blob) - at < n * rec.itemsize:
        raise _Unsupported("data shorter than the vertex records")
    pts = np.frombuffer(blob, rec, count=n, offset=at)
    return _columns(lambda c: pts[c], rec.names, n, "numpy")


# -- Open3D and the dispatch -------------------------------------------------------------------
def read_open3d(path: str | os.PathLike) -> PointColumns:
    """A ``.pcd`` / ``.ply`` file through ``open3d.t.io.read_point_cloud`` (the fallback).

    An empty (0-byte) file is 0 points; a header that is malformed or claims more points than the
    file holds (checked before Open3D allocates them), or a file Open3D cannot read or gives no
    positions for, is a one-line :class:`DatasetError`.
    """
    import open3d as o3d

    path = Path(path)
    size = path.stat().st_size
    if size:
        with path.open("rb") as f:
            head = f.read(_MAX_HEADER)
        (_pcd_layout if path.suffix.lower() == ".pcd" else _ply_layout)(path, head, size)
    try:
        cloud = o3d.t.io.read_point_cloud(str(path))
    except RuntimeError:  # Open3D's own one-paragraph errors
        raise DatasetError(f"{path}: Open3D cannot read it") from None
    if "positions" not in cloud.point:
        if path.stat().st_size == 0:
            return PointColumns(np.zeros((0, 4), np.float64), None, False, "open3d")
        raise DatasetError(f"{path}: Open3D cannot read it")
    xyz = cloud.point["positions"].numpy()
    n = len(xyz)
    have = set(cloud.point)
    parts = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    for name in (_first(have, INTENSITY_FIELDS), _first(have, RING_FIELDS), *TIME_FIELDS, *SPLIT_TIME_FIELDS):
        if name is not None and name in have:
            parts[name] = cloud.point[name].numpy()
    return _columns(lambda c: parts[c], parts, n, "open3d")


def read_point_cloud(path: str | os.PathLike, fast: bool = True) -> PointColumns:
    """One ``.pcd`` / ``.ply`` file -> :class:`PointColumns`: the numpy fast path where it handles
    the variant (``fast=True``), else Open3D. Raises :class:`DatasetError` (one line) for a file
    neither can read, or that cannot be opened."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".pcd", ".ply"):
        raise DatasetError(f"{path}: not a .pcd or .ply file")
    try:
        if fast:
            blob = path.read_bytes()
            try:
                return (read_pcd_fast if ext == ".pcd" else read_ply_fast)(path, blob)
            except _Unsupported as why:
                log.debug("%s: %s; reading it with Open3D", path, why)
        return read_open3d(path)
    except OSError as err:
        raise DatasetError(f"{path}: cannot read scan ({err.strerror or err})") from None
