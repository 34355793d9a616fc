"""ROS bags written by rosbags' own writers (ROS 2 sqlite3 and mcap, ROS 1) from the bundled
sample's scans: the bag reader gives the KITTI reader's scans exactly, PointCloud2 decoding
honours offsets, datatypes, byte order, point/row steps and NaN padding, and bad bags are one-line
errors. (The odometry runs on these bags are in test_outputs.py.)"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from caelo_graph import cli  # noqa: E402
from caelo_graph.errors import DatasetError  # noqa: E402
from caelo_graph.io.bags import BagSequence, decode_pointcloud2  # noqa: E402
from caelo_graph.io.datasets import guess_dataloader, open_path  # noqa: E402
from caelo_graph.io.kitti import SAMPLE_ROOT, KittiSequence  # noqa: E402

TS2 = get_typestore(Stores.ROS2_HUMBLE)
TS1 = get_typestore(Stores.ROS1_NOETIC)
PC2 = "sensor_msgs/msg/PointCloud2"
EPOCH = 1_700_000_000.0  # header stamps: EPOCH + the sample's times.txt

# The Velodyne ROS driver's layout: x y z, 4 bytes of padding, intensity, ring, time; 32 bytes a point.
VELODYNE = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("ring", 20, 4), ("time", 24, 7)]


def kitti_scans(n: int = 3) -> list:
    return list(KittiSequence(SAMPLE_ROOT, "00", frames=slice(0, n), vertical_correction_deg=0.0))


def ring_of(points: np.ndarray) -> np.ndarray:
    """A stand-in ring index from the elevation (64 rows over the HDL-64E's field of view)."""
    elev = np.nan_to_num(np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))))
    return np.clip(np.round((2.0 - elev) / (26.8 / 63)), 0, 63).astype(np.uint16)


def cloud_msg(ts, points: np.ndarray, intensity: np.ndarray, stamp: float, layout=VELODYNE,
              bigendian: bool = False, point_step: int = 32, height: int = 1, row_pad: int = 0,
              frame_id: str = "velodyne"):
    """A sensor_msgs/PointCloud2 of the typestore ``ts`` with the given layout (fields, offsets)."""
    T = ts.types
    order = ">" if bigendian else "<"
    kinds = {7: "f4", 4: "u2", 8: "f8", 2: "u1", 6: "u4"}
    n = len(points)
    width = n // height
    dtype = np.dtype({"names": [f[0] for f in layout], "formats": [order + kinds[f[2]] for f in layout],
                      "offsets": [f[1] for f in layout], "itemsize": point_step})
    rec = np.zeros(n, dtype)
    values = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2], "intensity": intensity,
              "reflectance": intensity, "ring": ring_of(points) if n else np.zeros(0),
              "time": np.linspace(0, 0.1, n), "a": points[:, 0], "b": points[:, 1], "c": points[:, 2]}
    for name in dtype.names:
        rec[name] = values[name]
    rows = rec.view(np.uint8).reshape(height, width * point_step)
    if row_pad:
        rows = np.concatenate([rows, np.zeros((height, row_pad), np.uint8)], axis=1)
    fields = [T["sensor_msgs/msg/PointField"](name=f[0], offset=f[1], datatype=f[2], count=1) for f in layout]
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    sec = int(stamp)
    extra = {"seq": 0} if "seq" in Header.__dataclass_fields__ else {}
    header = Header(stamp=Time(sec=sec, nanosec=int(round((stamp - sec) * 1e9))), frame_id=frame_id, **extra)
    return T[PC2](header=header, height=height, width=width, fields=fields, is_bigendian=bigendian,
                  point_step=point_step, row_step=width * point_step + row_pad,
                  data=np.ascontiguousarray(rows).reshape(-1), is_dense=False)


def write_bag(path: Path, kind: str, scans: list, topics: dict | None = None, layout=VELODYNE) -> Path:
    """Write ``scans`` with rosbags' writer: kind 'sqlite3', 'mcap' (ROS 2 folders) or 'ros1' (.bag).

    topics: {topic: msgtype}; each PointCloud2 topic gets every scan, a String topic a text.
    """
    topics = topics or {"/velodyne_points": PC2}
    ts = TS1 if kind == "ros1" else TS2
    if kind == "ros1":
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.SQLITE3 if kind == "sqlite3" else StoragePlugin.MCAP
        writer = Writer2(path, version=9, storage_plugin=plugin)
    with writer:
        conns = {t: writer.add_connection(t, m, typestore=ts) for t, m in topics.items()}
        for s in scans:
            stamp = EPOCH + s.stamp
            for topic, msgtype in topics.items():
                if msgtype == PC2:
                    msg = cloud_msg(ts, s.points.astype(np.float32), s.intensity, stamp, layout=layout)
                else:
                    msg = ts.types[msgtype](data=f"scan {s.index}")
                raw = ts.serialize_ros1(msg, msgtype) if kind == "ros1" else ts.serialize_cdr(msg, msgtype)
                writer.write(conns[topic], int(round(stamp * 1e9)), raw)
    return path


@pytest.fixture(scope="module")
def scans() -> list:
    return kitti_scans(3)


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory, scans: list) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("bags")
    return {
        "sqlite3": write_bag(base / "drive_sqlite3", "sqlite3", scans),
        "mcap": write_bag(base / "drive_mcap", "mcap", scans),
        "ros1": write_bag(base / "drive.bag", "ros1", scans),
    }


# -- the reader ------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["sqlite3", "mcap", "ros1"])
def test_bag_scans_equal_the_kitti_reader(bags: dict[str, Path], scans: list, kind: str) -> None:
    assert guess_dataloader(bags[kind]) == "rosbag"
    seq = BagSequence(bags[kind])
    assert len(seq) == 3 and seq.gt_poses is None and seq.topic == "/velodyne_points"
    assert seq.frame_id == "velodyne" and seq.ring_count is not None and seq.ring_count > 40
    got = list(seq)
    for a, b in zip(got, scans):
        assert a.index == b.index
        np.testing.assert_array_equal(a.points, b.points)  # the sample's float32 values, exactly
        np.testing.assert_array_equal(a.intensity, b.intensity)
        assert a.stamp == pytest.approx(EPOCH + b.stamp, abs=1e-6)  # the header's stamp
    # random access, negative positions, slices
    np.testing.assert_array_equal(seq[-1].points, scans[2].points)
    part = BagSequence(bags[kind], frames=slice(1, None))
    assert len(part) == 2 and part[0].index == 0
    np.testing.assert_array_equal(part[0].points, scans[1].points)
    rev = BagSequence(bags[kind], frames=slice(None, None, -1))
    np.testing.assert_array_equal([len(s.points) for s in rev], [len(s.points) for s in scans[::-1]])


def test_bare_storage_files_open_too(bags: dict[str, Path]) -> None:
    for kind in ("sqlite3", "mcap"):
        files = [p for p in bags[kind].iterdir() if p.suffix in (".db3", ".mcap")]
        assert len(files) == 1
        assert guess_dataloader(files[0]) == "rosbag"
        assert len(BagSequence(files[0])) == 3


def test_vertical_correction_is_off_for_bags_unless_set(bags: dict[str, Path], scans: list) -> None:
    from caelo_graph.config import load_config

    default = open_path(bags["mcap"], load_config())
    assert default.vertical_correction_deg == 0.0
    np.testing.assert_array_equal(default[0].points, scans[0].points)
    explicit = open_path(bags["mcap"], load_config(), vertical_correction_deg=0.22)
    assert explicit.vertical_correction_deg == 0.22
    changed = open_path(bags["mcap"], load_config(None, ["data.vertical_correction_deg=0.3"]))
    assert changed.vertical_correction_deg == 0.3


def test_topic_choice(tmp_path: Path, scans: list) -> None:
    two = write_bag(tmp_path / "two", "mcap", scans[:1], {"/front": PC2, "/rear": PC2, "/chatter": "std_msgs/msg/String"})
    with pytest.raises(DatasetError, match=r"2 PointCloud2 topics, pick one with --topic: /front, /rear"):
        BagSequence(two)
    assert BagSequence(two, topic="/rear").topic == "/rear"
    with pytest.raises(DatasetError, match=r"no topic /nope \(topics: /chatter \[std_msgs/msg/String\], /front"):
        BagSequence(two, topic="/nope")
    with pytest.raises(DatasetError, match="topic /chatter is std_msgs/msg/String, not sensor_msgs/PointCloud2"):
        BagSequence(two, topic="/chatter")


# -- PointCloud2 decoding, on messages the typestore serialised and deserialised -----------------
def roundtrip(msg):
    return TS2.deserialize_cdr(TS2.serialize_cdr(msg, PC2), PC2)


@pytest.mark.parametrize("bigendian", [False, True])
def test_decoding_honours_layout_byte_order_and_row_padding(scans: list, bigendian: bool) -> None:
    pts = scans[0].points[:3000].astype(np.float32)
    inten = scans[0].intensity[:3000]
    # reordered fields, float64 z, a uint16 intensity, odd point_step, 2 rows with 12 padding bytes each
    layout = [("intensity", 0, 4), ("y", 2, 7), ("x", 6, 7), ("z", 10, 8), ("ring", 18, 4)]
    msg = roundtrip(cloud_msg(TS2, pts, (inten * 65535).astype(np.uint16), 5.0, layout=layout,
                              bigendian=bigendian, point_step=23, height=2, row_pad=12))
    cloud = decode_pointcloud2(msg)
    np.testing.assert_array_equal(cloud.xyz, pts.astype(np.float64))
    np.testing.assert_allclose(cloud.intensity, np.floor(inten * 65535) / 65535, atol=1e-6)  # uint16 -> [0, 1]
    np.testing.assert_array_equal(cloud.ring, ring_of(pts))
    assert cloud.time is None


def test_nan_padding_is_dropped_and_time_read(scans: list) -> None:
    pts = scans[0].points[:4000].astype(np.float32).copy()
    pts[::7] = np.nan  # an organised cloud's empty returns
    msg = roundtrip(cloud_msg(TS2, pts, scans[0].intensity[:4000], 1.0, height=4))
    cloud = decode_pointcloud2(msg)
    keep = np.isfinite(pts).all(axis=1)
    np.testing.assert_array_equal(cloud.xyz, pts[keep].astype(np.float64))
    np.testing.assert_allclose(cloud.time, np.linspace(0, 0.1, 4000)[keep].astype(np.float32))
    assert len(cloud.ring) == keep.sum()


def test_decoding_errors_are_one_line(scans: list) -> None:
    pts = scans[0].points[:100].astype(np.float32)
    bad = roundtrip(cloud_msg(TS2, pts, scans[0].intensity[:100], 1.0, layout=[("a", 0, 7), ("b", 4, 7), ("c", 8, 7)],
                              point_step=12))
    with pytest.raises(DatasetError, match=r"PointCloud2 has no x/y/z field \(fields: a, b, c\)"):
        decode_pointcloud2(bad)
    outside = roundtrip(cloud_msg(TS2, pts, scans[0].intensity[:100], 1.0, point_step=32))
    outside.fields[2].offset = 30
    with pytest.raises(DatasetError, match="does not fit in point_step 32"):
        decode_pointcloud2(outside)


# -- bad bags through the command: one line, exit 2 --------------------------------------------------
def one_line_error(capsys: pytest.CaptureFixture, argv: list[str], words: str) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if "error" in ln]
    assert "Traceback" not in err and len(lines) == 1 and words in lines[0], err


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize("kind", ["sqlite3", "mcap", "ros1"])
def test_truncated_bag_is_one_line_error(tmp_path: Path, bags: dict[str, Path], kind: str,
                                         capsys: pytest.CaptureFixture) -> None:
    src = bags[kind]
    dst = tmp_path / src.name
    (shutil.copytree if src.is_dir() else shutil.copy)(src, dst)
    storage = dst if dst.is_file() else next(p for p in dst.iterdir() if p.suffix in (".db3", ".mcap"))
    truncate(storage)
    one_line_error(capsys, ["odom", str(dst), "--no-progress", "--out", str(tmp_path / "out")], str(dst))
    assert not (tmp_path / "out").exists()


def test_bag_without_pointcloud2_is_one_line_error(tmp_path: Path, scans: list, capsys: pytest.CaptureFixture) -> None:
    bag = write_bag(tmp_path / "chatter", "sqlite3", scans[:1], {"/chatter": "std_msgs/msg/String"})
    one_line_error(capsys, ["odom", str(bag), "--no-progress"], "no sensor_msgs/PointCloud2 topic (topics: /chatter")


def test_wrong_topic_is_one_line_error(bags: dict[str, Path], capsys: pytest.CaptureFixture) -> None:
    one_line_error(capsys, ["odom", str(bags["ros1"]), "--topic", "/points", "--no-progress"],
                   "no topic /points (topics: /velodyne_points [sensor_msgs/msg/PointCloud2])")


def test_cloud_without_xyz_is_one_line_error(tmp_path: Path, scans: list, capsys: pytest.CaptureFixture) -> None:
    bag = write_bag(tmp_path / "abc", "mcap", scans[:1], layout=[("a", 0, 7), ("b", 4, 7), ("c", 8, 7)])
    one_line_error(capsys, ["odom", str(bag), "--no-progress"], "PointCloud2 has no x/y/z field (fields: a, b, c)")


def test_topic_on_a_folder_and_unknown_path_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    one_line_error(capsys, ["odom", str(tmp_path / "missing.bag"), "--no-progress"], "not found")
    (tmp_path / "notes.txt").write_text("hello")
    one_line_error(capsys, ["odom", str(tmp_path), "--no-progress"], "not a KITTI tree, a bag or a folder")
    one_line_error(capsys, ["odom", str(SAMPLE_ROOT), "--topic", "/x", "--no-progress"], "--topic is for bags")


@pytest.mark.parametrize("bad_at", [0, 1])
def test_a_field_claiming_2_31_values_is_one_unreadable_scan(tmp_path: Path, scans: list, bad_at: int) -> None:
    """A PointField with count 2^31 - 1 (a dtype numpy cannot even build): the decoder's one-line
    error, and in the bag an empty scan flagged 'unreadable' between good ones, first or not."""
    writer = Writer2(tmp_path / "bad", version=9, storage_plugin=StoragePlugin.SQLITE3)
    with writer:
        conn = writer.add_connection("/velodyne_points", PC2, typestore=TS2)
        for k, s in enumerate(scans):
            msg = cloud_msg(TS2, s.points.astype(np.float32), s.intensity, EPOCH + s.stamp)
            if k == bad_at:
                msg.fields[3].count = 2**31 - 1
                with pytest.raises(DatasetError, match=r"'intensity' \(offset 16, 2147483647 x 4 bytes\) does not fit"):
                    decode_pointcloud2(roundtrip(msg))
            writer.write(conn, int(round((EPOCH + s.stamp) * 1e9)), TS2.serialize_cdr(msg, PC2))
    read = list(BagSequence(tmp_path / "bad"))
    assert [s.flags for s in read] == [("unreadable",) if k == bad_at else () for k in range(3)]
    for k in set(range(3)) - {bad_at}:
        np.testing.assert_array_equal(read[k].points, scans[k].points.astype(np.float32).astype(np.float64))
    assert read[bad_at].points.shape == (0, 3)


@pytest.mark.parametrize("name,datatype,scale", [("t", 6, 1e9), ("offset_time", 6, 1e9), ("timestamp", 8, 1.0)])
def test_time_fields_of_any_name_and_unit_reach_the_scan(scans: list, name: str, datatype: int, scale: float) -> None:
    """Ouster's uint32 ``t`` and Livox's ``offset_time`` (ns) and an absolute float64 ``timestamp``
    (epoch seconds) all decode to float32 seconds from the cloud's start."""
    pts = scans[0].points[:2000].astype(np.float32)
    layout = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("time", 24, datatype)]
    msg = cloud_msg(TS2, pts, scans[0].intensity[:2000], 1.0, layout=layout)
    rec = np.frombuffer(bytes(msg.data), np.uint8).reshape(2000, 32).copy()
    t = np.linspace(0, 0.1, 2000)
    raw = (np.round(t * scale).astype("<u4") if datatype == 6 else (EPOCH + t).astype("<f8"))
    rec[:, 24 : 24 + raw.itemsize] = raw.view(np.uint8).reshape(2000, -1)
    msg.fields[-1].name = name
    msg.data = rec.reshape(-1)
    cloud = decode_pointcloud2(roundtrip(msg))
    assert cloud.time.dtype == np.float32
    np.testing.assert_allclose(cloud.time, t, atol=2e-6)
