"""ROS 1 and ROS 2 bags through ``rosbags`` (``AnyReader``), and ``sensor_msgs/PointCloud2`` decoding.

A bag is a ROS 1 ``.bag`` file (or several split ones), a ROS 2 bag folder (``metadata.yaml`` with
sqlite3 ``.db3`` or ``.mcap`` storage), or a bare ``.db3`` / ``.mcap`` file. One topic of type
``sensor_msgs/PointCloud2`` is read: the one given (``topic=``, ``--topic``), or the only one in
the bag; otherwise :class:`BagSequence` raises a one-line :class:`DatasetError` listing the topics.

Decoding (:func:`decode_pointcloud2`) honours every field's ``offset``, ``datatype`` and ``count``,
``is_bigendian``, ``point_step`` (padding between points), ``row_step`` (padding between rows of
organised clouds) and drops the points whose x, y or z is not finite (NaN padding of organised
or ``is_dense=false`` clouds). It reads x, y, z and, where present, intensity (``intensity``,
``reflectance``, ``reflectivity``, ``i``), ring (``ring``, ``channel``, ``line``) and per-point
time (:data:`caelo_graph.frontend.deskew.TIME_FIELDS`, or ``time_sec`` + ``time_nsec``; the unit
told by the span, :func:`~caelo_graph.frontend.deskew.seconds_from_start`) into ``Scan.time``.

Stamps are the message headers' ``stamp`` (seconds); a zero header stamp falls back to the bag's
receive time. Scans are read lazily: iterating streams the bag once in log-time order;
``seq[i]`` of a position not yet seen reads the log times of the topic once, then seeks.
A message that cannot be deserialised or decoded is an empty scan flagged ``"unreadable"`` (as
the KITTI reader does for a bad file); a bag whose storage is broken (truncated) is a
:class:`DatasetError` when it is opened or when the damaged part is reached.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph.errors import ConfigError, DatasetError
from caelo_graph.frontend.deskew import time_from_fields
from caelo_graph.io.kitti import correct_vertical_angle, format_frames, natural_key
from caelo_graph.types import Scan

log = logging.getLogger(__name__)

POINTCLOUD2 = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")

# sensor_msgs/PointField datatypes -> numpy kinds (byte order is added from is_bigendian).
_DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_INTENSITY = ("intensity", "reflectance", "reflectivity", "i")
_RING = ("ring", "channel", "line")


@dataclass(frozen=True)
class DecodedCloud:
    """One decoded PointCloud2, finite points only.

    xyz: (N, 3) float64, metres, the message's frame (``header.frame_id``).
    intensity: (N,) float32; float fields as recorded, integer fields scaled to [0, 1] by their
        type's maximum; zeros when the cloud has no intensity field.
    ring: (N,) int32 beam index, or None.
    time: (N,) float32 seconds from the cloud's first point, or None without a time field.
    """

    xyz: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray | None
    time: np.ndarray | None


def _first(names: dict[str, Any], candidates: tuple[str, ...]) -> str | None:
    return next((c for c in candidates if c in names), None)


def field_dtype(fields: list[Any], is_bigendian: bool, point_step: int) -> np.dtype:
    """The numpy structured dtype of one point: every field at its offset, ``point_step`` bytes.

    fields: ``sensor_msgs/PointField``-like objects (``name``, ``offset``, ``datatype``, ``count``).
    Fields of an unknown datatype, or that do not fit in ``point_step`` (checked before the dtype
    is built, so that a field claiming 2^31 values allocates nothing), and a ``point_step`` outside
    1 .. 2^31 - 1 bytes raise :class:`DatasetError`.
    """
    if not 0 < point_step < 2**31:
        raise DatasetError(f"PointCloud2 point_step {point_step} is not a point size (1 .. 2^31 - 1 bytes)")
    order = ">" if is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in fields:
        kind = _DATATYPES.get(int(f.datatype))
        if kind is None:
            raise DatasetError(f"PointCloud2 field '{f.name}' has unknown datatype {f.datatype}")
        count = max(int(getattr(f, "count", 1) or 1), 1)
        size = count * np.dtype(kind).itemsize
        if int(f.offset) < 0 or int(f.offset) + size > point_step:
            raise DatasetError(
                f"PointCloud2 field '{f.name}' (offset {f.offset}, {count} x {np.dtype(kind).itemsize} bytes) "
                f"does not fit in point_step {point_step}"
            )
        fmt = np.dtype(order + kind) if count == 1 else np.dtype((order + kind, (count,)))
        if not f.name or f.name in names:
            continue  # unnamed padding fields, duplicates: the first one wins
        names.append(f.name)
        formats.append(fmt)
        offsets.append(int(f.offset))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def _xyz(pts: np.ndarray, dtype: np.dtype, n: int) -> np.ndarray:
    """(n, 3) float64 from the x, y, z fields: one strided copy when they are three scalars of one
    type side by side (the usual layout), else field by field."""
    fx, fy, fz = (dtype.fields[c] for c in ("x", "y", "z"))
    t, off = fx[0], fx[1]
    if (t.shape == () and fy[0] == t and fz[0] == t and fy[1] == off + t.itemsize and fz[1] == off + 2 * t.itemsize
            and off % t.itemsize == 0 and dtype.itemsize % t.itemsize == 0):
        flat = pts.view(np.uint8).reshape(n, dtype.itemsize).view(t)  # (n, point_step / size)
        k = off // t.itemsize
        return flat[:, k : k + 3].astype(np.float64)
    xyz = np.empty((n, 3), np.float64)
    for k, c in enumerate(("x", "y", "z")):
        col = pts[c]
        xyz[:, k] = col if col.ndim == 1 else col[:, 0]
    return xyz


def check_xyz_fields(msg: Any) -> None:
    """A one-line :class:`DatasetError` for a PointCloud2 without an x, y or z field."""
    names = [f.name for f in msg.fields]
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing:
        have = ", ".join(names) or "none"
        raise DatasetError(f"PointCloud2 has no {'/'.join(missing)} field (fields: {have})")


def decode_pointcloud2(msg: Any) -> DecodedCloud:
    """A ``sensor_msgs/PointCloud2`` (any object with its attributes) -> :class:`DecodedCloud`.

    Raises :class:`DatasetError` (one line) for a cloud without x, y, z fields, fields that do not
    fit the point, a ``row_step`` shorter than ``width * point_step``, or data shorter than
    ``height * row_step``.
    """
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    names = {f.name: f for f in msg.fields}
    check_xyz_fields(msg)
    dtype = field_dtype(list(msg.fields), bool(msg.is_bigendian), point_step)
    n = height * width
    if n == 0:
        empty = np.zeros(0, np.float32)
        return DecodedCloud(np.zeros((0, 3)), empty, None, None)
    if row_step < width * point_step:
        raise DatasetError(f"PointCloud2 row_step {row_step} < width {width} x point_step {point_step}")
    data = np.frombuffer(memoryview(msg.data).cast("B"), dtype=np.uint8)
    if data.size < height * row_step:
        raise DatasetError(f"PointCloud2 data has {data.size} bytes, expected height {height} x row_step {row_step}")
    if row_step == width * point_step:
        rows = data[: n * point_step]
    else:  # padding at the end of each row
        rows = np.ascontiguousarray(data[: height * row_step].reshape(height, row_step)[:, : width * point_step])
    pts = rows.view(dtype).reshape(-1)
    xyz = _xyz(pts, dtype, n)
    keep = None
    with np.errstate(over="ignore", invalid="ignore"):
        all_finite = bool(np.isfinite(xyz.sum()))  # fast path: a finite sum means every value is
    if not all_finite:
        finite = np.isfinite(xyz).all(axis=1)
        keep = None if finite.all() else finite
    if keep is not None:
        xyz = xyz[keep]

    def column(name: str | None) -> np.ndarray | None:
        if name is None:
            return None
        col = pts[name]
        col = col if col.ndim == 1 else col[:, 0]
        return col if keep is None else col[keep]

    inten = column(_first(names, _INTENSITY))
    if inten is None:
        intensity = np.zeros(len(xyz), np.float32)
    elif inten.dtype.kind in "iu":
        intensity = (inten.astype(np.float64) / np.iinfo(inten.dtype).max).astype(np.float32)
    else:
        intensity = inten.astype(np.float32)
    ring_col = column(_first(names, _RING))
    ring = None if ring_col is None else ring_col.astype(np.int32)
    time = time_from_fields(column, names)
    return DecodedCloud(xyz, intensity, ring, time)


def header_stamp(msg: Any, log_time_ns: int) -> float:
    """``header.stamp`` in seconds; the bag's receive time when the header has none (zero)."""
    stamp = getattr(getattr(msg, "header", None), "stamp", None)
    if stamp is not None:
        sec = int(getattr(stamp, "sec", 0))
        nsec = int(getattr(stamp, "nanosec", getattr(stamp, "nsec", 0)))
        if sec or nsec:
            return sec + nsec * 1e-9
    return log_time_ns * 1e-9


def bag_paths(path: Path) -> list[Path]:
    """What ``AnyReader`` opens for ``path``: a ROS 2 folder or storage file, or ROS 1 ``.bag`` file(s)
    (a folder holding only ``.bag`` files means all of them, split recordings in natural order)."""
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        bags = sorted(path.glob("*.bag"), key=lambda p: natural_key(p.name))
        if bags:
            return bags
    return [path]


def _one_line(err: BaseException) -> str:
    text = " ".join(str(a) for a in err.args) if err.args else type(err).__name__
    return " ".join(text.split()) or type(err).__name__


class BagSequence:
    """The PointCloud2 scans of one topic of a bag: ``len(seq)``, ``seq[i] -> Scan``, ``iter(seq)``.

    path: a ROS 1 ``.bag``, a folder of split ``.bag`` files, a ROS 2 bag folder or a ``.db3`` /
        ``.mcap`` file. topic: the PointCloud2 topic, or None for the only one.
    frames: a Python slice over the topic's messages (``--frames A:B``).
    vertical_correction_deg: see :func:`caelo_graph.io.kitti.correct_vertical_angle` (default 0:
        KITTI's fix does not apply to other sensors).

    ``gt_poses`` is None. ``stamp_source`` is ``"header"``. ``frame_id`` is the first message's
    ``header.frame_id``; ``ring_count`` the number of distinct rings in it (None without a ring
    field). Scan points are (N, 3) float64 in the sensor frame; ``Scan.ring`` is the cloud's ring
    field (None without one).
    """

    stamp_source = "header"
    pose_frame = "lidar"
    dataloader = "rosbag"
    motion_compensated = False

    def __init__(
        self,
        path: str | os.PathLike,
        topic: str | None = None,
        frames: slice | None = None,
        vertical_correction_deg: float = 0.0,
    ) -> None:
        self.path = Path(path).expanduser()
        if not self.path.exists():
            raise DatasetError(f"{self.path}: bag not found")
        self.inputs = [self.path]
        self.name = _safe_name(self.path)
        self.gt_poses: np.ndarray | None = None
        self.vertical_correction_deg = float(vertical_correction_deg)
        self._paths = bag_paths(self.path)
        self._log_times: list[int] | None = None
        with self._open() as reader:
            self.topic, count = self._pick_topic(reader, topic)
            if count == 0:
                raise DatasetError(f"{self.path}: topic {self.topic} has no messages")
            first = self._first_message(reader)
        self._count = count
        sel = frames if frames is not None else slice(None)
        if sel.step == 0:
            raise ConfigError("--frames: step must not be 0")
        self.positions = np.arange(count)[sel]
        if len(self.positions) == 0:
            raise DatasetError(f"{self.path}: --frames {format_frames(sel)} selects no scans of {count}")
        self.frame_id = str(getattr(getattr(first, "header", None), "frame_id", ""))
        check_xyz_fields(first)  # no x/y/z fields: a one-line error before the first frame
        try:
            ring = decode_pointcloud2(first).ring
        except DatasetError as err:  # a bad first cloud is an unreadable scan, as any other
            log.warning("%s: the first message of %s cannot be decoded (%s)", self.path, self.topic, err)
            ring = None
        self.ring_count = None if ring is None or len(ring) == 0 else int(len(np.unique(ring)))

    # -- opening ---------------------------------------------------------------------------------
    def _open(self) -> Any:
        try:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
        except ImportError as err:  # pragma: no cover - a runtime dependency
            raise DatasetError(f"reading bags needs the 'rosbags' package ({err})") from None
        try:
            return _Opened(AnyReader(self._paths, default_typestore=get_typestore(Stores.LATEST)), self.path)
        except Exception as err:  # rosbags' errors, FileNotFoundError, sqlite3/mcap errors
            raise DatasetError(f"{self.path}: cannot open the bag ({_one_line(err)})") from None

    def _pick_topic(self, reader: Any, topic: str | None) -> tuple[str, int]:
        topics = {name: info for name, info in reader.topics.items()}
        clouds = sorted(n for n, i in topics.items() if i.msgtype in POINTCLOUD2)
        listing = ", ".join(f"{n} [{i.msgtype}]" for n, i in sorted(topics.items())) or "none"
        if topic is None:
            if not clouds:
                raise DatasetError(f"{self.path}: no sensor_msgs/PointCloud2 topic (topics: {listing})")
            if len(clouds) > 1:
                raise DatasetError(
                    f"{self.path}: {len(clouds)} PointCloud2 topics, pick one with --topic: {', '.join(clouds)}"
                )
            topic = clouds[0]
        elif topic not in topics:
            raise DatasetError(f"{self.path}: no topic {topic} (topics: {listing})")
        elif topics[topic].msgtype not in POINTCLOUD2:
            raise DatasetError(
                f"{self.path}: topic {topic} is {topics[topic].msgtype}, not sensor_msgs/PointCloud2"
                f" (PointCloud2 topics: {', '.join(clouds) or 'none'})"
            )
        return topic, int(topics[topic].msgcount)

    def _connections(self, reader: Any) -> list[Any]:
        return [c for c in reader.connections if c.topic == self.topic]

    def _first_message(self, reader: Any) -> Any:
        for conn, _t, raw in self._stream(reader):
            try:
                return reader.deserialize(raw, conn.msgtype)
            except Exception as err:
                raise DatasetError(f"{self.path}: first message of {self.topic} cannot be read ({_one_line(err)})") from None
        raise DatasetError(f"{self.path}: topic {self.topic} has no messages")

    def _stream(self, reader: Any, start: int | None = None, stop: int | None = None) -> Iterator[tuple]:
        """The topic's raw messages; a storage error is a one-line DatasetError."""
        gen = reader.messages(connections=self._connections(reader), start=start, stop=stop)
        while True:
            try:
                item = next(gen)
            except StopIteration:
                return
            except Exception as err:
                raise DatasetError(f"{self.path}: cannot read the bag ({_one_line(err)})") from None
            yield item

    # -- scans -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.positions)

    def _scan(self, i: int, reader: Any, conn: Any, log_time: int, raw: bytes) -> Scan:
        flags: tuple[str, ...] = ()
        try:
            msg = reader.deserialize(raw, conn.msgtype)
            cloud = decode_pointcloud2(msg)
            stamp = header_stamp(msg, log_time)
        except Exception as err:
            log.warning("%s: message %d of %s cannot be read (%s); using an empty scan (flagged 'unreadable')",
                        self.path, int(self.positions[i]), self.topic, _one_line(err))
            cloud = DecodedCloud(np.zeros((0, 3)), np.zeros(0, np.float32), None, None)
            stamp, flags = log_time * 1e-9, ("unreadable",)
        if len(cloud.xyz) == 0 and not flags:
            log.warning("%s: message %d of %s: empty scan (0 points)", self.path, int(self.positions[i]), self.topic)
            flags = ("empty",)
        points = correct_vertical_angle(cloud.xyz, self.vertical_correction_deg)
        return Scan(index=i, stamp=stamp, points=points, intensity=cloud.intensity, flags=flags, ring=cloud.ring,
                    time=cloud.time)

    def __iter__(self) -> Iterator[Scan]:
        if len(self.positions) > 1 and np.any(np.diff(self.positions) <= 0):
            for i in range(len(self)):  # a reversed or shuffled selection: seek each
                yield self[i]
            return
        wanted = {int(p): k for k, p in enumerate(self.positions)}
        last = int(self.positions[-1])
        with self._open() as reader:
            for pos, (conn, t, raw) in enumerate(self._stream(reader)):
                k = wanted.get(pos)
                if k is not None:
                    yield self._scan(k, reader, conn, t, raw)
                if pos >= last:
                    return

    def _index(self) -> list[int]:
        """The log times (ns) of the topic's messages, read once (only for random access)."""
        if self._log_times is None:
            with self._open() as reader:
                self._log_times = [t for _c, t, _r in self._stream(reader)]
        return self._log_times

    def __getitem__(self, i: int) -> Scan:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i = i % len(self)
        pos = int(self.positions[i])
        times = self._index()
        t = times[pos]
        nth = pos - times.index(t)  # messages sharing one log time: the n-th of them
        with self._open() as reader:
            for k, (conn, lt, raw) in enumerate(self._stream(reader, start=t, stop=t + 1)):
                if k == nth:
                    return self._scan(i, reader, conn, lt, raw)
        raise DatasetError(f"{self.path}: message {pos} of {self.topic} not found on a second read")


class _Opened:
    """``with`` around an AnyReader whose errors on open and close are one-line DatasetErrors."""

    def __init__(self, reader: Any, path: Path) -> None:
        self.reader, self.path = reader, path

    def __enter__(self) -> Any:
        try:
            self.reader.open()
        except Exception as err:
            raise DatasetError(f"{self.path}: cannot open the bag ({_one_line(err)})") from None
        return self.reader

    def __exit__(self, *exc: object) -> None:
        try:
            self.reader.close()
        except Exception:  # closing a half-read bag must not hide the error that got us here
            pass


def _safe_name(path: Path) -> str:
    """A results-folder name from the bag's name (``drive.bag`` -> ``drive``)."""
    stem = path.stem if path.is_file() else path.name
    cleaned = "".join(c if c.isalnum() or c in "-_." else "_" for c in stem).strip("._")
    return cleaned or "bag"
