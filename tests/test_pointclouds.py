"""The numpy .pcd/.ply readers (io/pointclouds.py): the same numbers as Open3D's readers on files
written by Open3D (binary, ascii, PCD binary_compressed; with and without intensity and ring),
known answers on headers Open3D does not write (field order, padding, COUNT > 1, big-endian PLY,
elements around the vertices), and the fall-back to Open3D for what the fast path leaves."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from caelo_graph.errors import DatasetError
from caelo_graph.io import pointclouds
from caelo_graph.io.pointclouds import read_open3d, read_pcd_fast, read_ply_fast, read_point_cloud

N = 20_000  # points of the sample scan used (the ascii files parse slowly)


@pytest.fixture(scope="module")
def cloud(sample_scan) -> dict[str, np.ndarray]:
    """The first N points of the sample's first scan, float32 as a driver writes them, with its
    reflectance and a made-up uint16 ring id."""
    xyz = np.asarray(sample_scan.points[:N], np.float32)
    return {"xyz": xyz, "intensity": np.asarray(sample_scan.intensity[:N], np.float32)[:, None],
            "ring": (np.arange(N) % 64).astype(np.uint16)[:, None]}


def write_open3d(path: Path, attrs: dict[str, np.ndarray], **opts: bool) -> Path:
    import open3d as o3d

    pc = o3d.t.geometry.PointCloud()
    for name, values in attrs.items():
        pc.point["positions" if name == "xyz" else name] = o3d.core.Tensor(values)
    assert o3d.t.io.write_point_cloud(str(path), pc, **opts)
    return path


VARIANTS = [("pcd", {}), ("pcd", {"write_ascii": True}), ("pcd", {"compressed": True}),
            ("ply", {}), ("ply", {"write_ascii": True})]
IDS = ["pcd-binary", "pcd-ascii", "pcd-compressed", "ply-binary", "ply-ascii"]


@pytest.mark.parametrize("ext,opts", VARIANTS, ids=IDS)
@pytest.mark.parametrize("fields", [("xyz",), ("xyz", "intensity"), ("xyz", "intensity", "ring")])
def test_fast_reader_equals_open3d_on_open3d_files(tmp_path: Path, cloud: dict, ext: str, opts: dict,
                                                   fields: tuple) -> None:
    path = write_open3d(tmp_path / f"scan.{ext}", {f: cloud[f] for f in fields}, **opts)
    fast, slow = read_point_cloud(path), read_open3d(path)
    assert fast.reader == "numpy" and slow.reader == "open3d"
    np.testing.assert_array_equal(fast.xyzi, slow.xyzi)
    assert fast.xyzi.dtype == np.float32 and fast.xyzi.shape == (N, 4)  # float32 fields: exact in float32
    assert fast.has_intensity == slow.has_intensity == ("intensity" in fields)
    if "ring" in fields:
        assert fast.ring.dtype == np.int32
        np.testing.assert_array_equal(fast.ring, slow.ring)
        np.testing.assert_array_equal(fast.ring, cloud["ring"][:, 0])
    else:
        assert fast.ring is None and slow.ring is None
    if not opts.get("write_ascii"):  # binary files: the values as written
        np.testing.assert_array_equal(fast.xyzi[:, :3], cloud["xyz"])
    if "intensity" not in fields:
        assert not fast.xyzi[:, 3].any()


@pytest.mark.parametrize("ext,opts", VARIANTS, ids=IDS)
def test_doubles_integer_intensity_normals_and_colours(tmp_path: Path, ext: str, opts: dict) -> None:
    """float64 positions, uint8 intensity kept as recorded (255 reads 255.0, as Open3D gives it), and
    normals and colours beside them (ignored; float64 as the positions: Open3D's PCD writer labels
    normals of another dtype with the positions' size)."""
    rng = np.random.default_rng(0)
    attrs = {"xyz": rng.normal(size=(500, 3)) * 30, "intensity": rng.integers(0, 256, (500, 1)).astype(np.uint8),
             "normals": rng.normal(size=(500, 3)), "colors": rng.random((500, 3))}
    path = write_open3d(tmp_path / f"d.{ext}", attrs, **opts)
    fast, slow = read_point_cloud(path), read_open3d(path)
    assert fast.reader == "numpy"
    np.testing.assert_array_equal(fast.xyzi, slow.xyzi)
    np.testing.assert_array_equal(fast.xyzi[:, 3], attrs["intensity"][:, 0])
    if not opts.get("write_ascii"):
        np.testing.assert_array_equal(fast.xyzi[:, :3], attrs["xyz"])


# -- hand-written headers: known answers ------------------------------------------------------------
def pcd_bytes(header: str, body: bytes) -> bytes:
    return ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n" + header).encode() + body


def test_pcd_binary_field_order_padding_and_count(tmp_path: Path) -> None:
    """intensity first, a 4-byte '_' pad, x as float64, y z float32, COUNT 3 'normal' field, ring u1."""
    rec = np.dtype([("intensity", "<u2"), ("_", "<f4"), ("x", "<f8"), ("y", "<f4"), ("z", "<f4"),
                    ("normal", "<f4", (3,)), ("ring", "u1")])
    pts = np.zeros(3, rec)
    pts["intensity"] = [7, 65535, 0]
    pts["_"] = np.nan
    pts["x"], pts["y"], pts["z"] = [1.5, -2.25, 1e10], [0.1, 0.2, 0.3], [-1, 0, 1]
    pts["normal"] = 9.0
    pts["ring"] = [3, 0, 63]
    header = ("FIELDS intensity _ x y z normal ring\nSIZE 2 4 8 4 4 4 1\nTYPE U F F F F F U\n"
              "COUNT 1 1 1 1 1 3 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 5 5 5 1 0 0 0\nPOINTS 3\nDATA binary\n")
    path = tmp_path / "hand.pcd"
    path.write_bytes(pcd_bytes(header, pts.tobytes()))
    cols = read_point_cloud(path)
    assert cols.reader == "numpy" and cols.has_intensity
    np.testing.assert_array_equal(cols.xyzi, [[1.5, np.float32(0.1), -1, 7], [-2.25, np.float32(0.2), 0, 65535],
                                              [1e10, np.float32(0.3), 1, 0]])
    np.testing.assert_array_equal(cols.ring, [3, 0, 63])
    # the same points as ascii (a COUNT 3 field is three numbers; the pad one)
    lines = "".join(f"{i} nan {x!r} {y} {z} 9 9 9 {r}\n" for i, x, y, z, r in
                    zip([7, 65535, 0], [1.5, -2.25, 1e10], [0.1, 0.2, 0.3], [-1, 0, 1], [3, 0, 63]))
    path.write_bytes(pcd_bytes(header.replace("DATA binary", "DATA ascii"), lines.encode()))
    asc = read_point_cloud(path)
    assert asc.reader == "numpy"
    np.testing.assert_array_equal(asc.xyzi, cols.xyzi)  # y rounded to its float32 type, as stored
    np.testing.assert_array_equal(asc.ring, cols.ring)


def test_pcd_without_count_line_and_a_reflectance_intensity(tmp_path: Path) -> None:
    header = "FIELDS x y z reflectance\nSIZE 4 4 4 4\nTYPE F F F F\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n"
    body = np.array([[1, 2, 3, 0.5], [4, 5, 6, 0.25]], "<f4").tobytes()
    path = tmp_path / "r.pcd"
    path.write_bytes(pcd_bytes(header, body))
    cols = read_point_cloud(path)
    np.testing.assert_array_equal(cols.xyzi, [[1, 2, 3, 0.5], [4, 5, 6, 0.25]])
    assert cols.ring is None


def ply_bytes(fmt: str, props: list[tuple[str, str]], n: int, body: bytes, before: str = "", after: str = "") -> bytes:
    head = f"ply\nformat {fmt} 1.0\ncomment by numpy\n{before}element vertex {n}\n"
    head += "".join(f"property {t} {name}\n" for t, name in props) + after + "end_header\n"
    return head.encode() + body


def test_ply_big_endian_any_types_and_elements_around_the_vertices(tmp_path: Path) -> None:
    props = [("ushort", "ring"), ("double", "x"), ("float32", "y"), ("float", "z"), ("uchar", "intensity"),
             ("int", "extra")]
    rec = np.dtype([("ring", ">u2"), ("x", ">f8"), ("y", ">f4"), ("z", ">f4"), ("intensity", "u1"), ("extra", ">i4")])
    pts = np.zeros(2, rec)
    pts["ring"], pts["x"], pts["y"], pts["z"], pts["intensity"] = [5, 1], [1.25, -3.5], [2, 4], [3, 5], [255, 1]
    before = np.array([(1, 2.0)], dtype=[("a", ">i4"), ("b", ">f8")])  # one fixed-size record first
    faces = b"\x03" + np.array([0, 1, 0], ">i4").tobytes()  # a face list after: ignored
    path = tmp_path / "be.ply"
    path.write_bytes(ply_bytes("binary_big_endian", props, 2, before.tobytes() + pts.tobytes() + faces,
                               before="element camera 1\nproperty int a\nproperty double b\n",
                               after="element face 1\nproperty list uchar int vertex_indices\n"))
    cols = read_point_cloud(path)
    assert cols.reader == "numpy"
    np.testing.assert_array_equal(cols.xyzi, [[1.25, 2, 3, 255], [-3.5, 4, 5, 1]])
    np.testing.assert_array_equal(cols.ring, [5, 1])
    # little-endian and ascii versions of it read the same
    path.write_bytes(ply_bytes("binary_little_endian", props, 2, pts.astype(rec.newbyteorder("<")).tobytes()))
    np.testing.assert_array_equal(read_point_cloud(path).xyzi, cols.xyzi)
    text = b"7 1.5\n5 1.25 2 3 255 0\n1 -3.5 4 5 1 -9\n3 0 1 0\n"
    path.write_bytes(ply_bytes("ascii", props, 2, text, before="element camera 1\nproperty int a\nproperty double b\n",
                               after="element face 1\nproperty list uchar int vertex_indices\n"))
    asc = read_point_cloud(path)
    assert asc.reader == "numpy"
    np.testing.assert_array_equal(asc.xyzi, cols.xyzi)
    np.testing.assert_array_equal(asc.ring, [5, 1])


def test_lzf_decoder_known_stream() -> None:
    """Literals, a short overlapping back reference and a long one (length byte), against the rules
    of liblzf's lzf_decompress; the compiled kernel and the Python function agree."""
    stream = bytes([2]) + b"abc"          # 3 literals
    stream += bytes([3 << 5, 2])          # length 3 + 2 = 5, distance 2 + 1 = 3: "abcab"
    stream += bytes([7 << 5, 4, 7])       # length 7 + 4 + 2 = 13, distance 8: repeats
    expected = bytearray(b"abc")
    for _ in range(5):
        expected.append(expected[-3])
    for _ in range(13):
        expected.append(expected[-8])
    src = np.frombuffer(stream, np.uint8)
    for decode in (pointclouds._lzf_decompress, pointclouds._lzf_kernel()):
        out = np.zeros(len(expected), np.uint8)
        assert decode(src, out) == len(expected) and out.tobytes() == bytes(expected)
        assert decode(src, np.zeros(4, np.uint8)) == -1  # output too short: corrupt
        assert decode(np.frombuffer(bytes([3 << 5, 9]), np.uint8), np.zeros(9, np.uint8)) == -1  # before start


# -- what the fast path leaves to Open3D -------------------------------------------------------------
def test_variants_left_to_open3d(tmp_path: Path, cloud: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(pointclouds._Unsupported):  # a list property in the vertices
        read_ply_fast(tmp_path / "x.ply", ply_bytes("ascii", [("float", "x"), ("list uchar int", "idx")], 0, b""))
    with pytest.raises(DatasetError, match="header claims 9 points"):  # a truncated binary PCD: refused
        read_pcd_fast(tmp_path / "x.pcd", pcd_bytes("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 9\nPOINTS 9\n"
                                                    "DATA binary\n", b"\0" * 20))
    # without numba a compressed PCD goes to Open3D, with the same numbers
    path = write_open3d(tmp_path / "c.pcd", cloud, compressed=True)
    monkeypatch.setattr(pointclouds, "_lzf_kernel", lambda: None)
    cols = read_point_cloud(path)
    assert cols.reader == "open3d"
    np.testing.assert_array_equal(cols.xyzi[:, :3], cloud["xyz"])
    np.testing.assert_array_equal(cols.ring, cloud["ring"][:, 0])


def test_bad_files_are_one_line_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pcd"
    bad.write_bytes(b"garbage, not a PCD")
    with pytest.raises(DatasetError, match=r"bad.pcd: not a PCD file \(no end of header\)"):
        read_point_cloud(bad)
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    assert read_point_cloud(empty).xyzi.shape == (0, 4)
    with pytest.raises(DatasetError, match="cannot read scan"):
        read_point_cloud(tmp_path / "missing.ply")
    with pytest.raises(DatasetError, match="not a .pcd or .ply"):
        read_point_cloud(tmp_path / "scan.las")


# -- one bad file among good ones; headers that lie about their size --------------------------------
def _pcd_header(fields: str, sizes: str, counts: str, n: str, data: str = "binary") -> bytes:
    return pcd_bytes(f"FIELDS {fields}\nSIZE {sizes}\nTYPE F F F\nCOUNT {counts}\nWIDTH {n}\nHEIGHT 1\n"
                     f"POINTS {n}\nDATA {data}\n", b"")


def _bad_files(xyz: np.ndarray) -> dict[str, bytes]:
    """Files of the sample's points whose header is malformed or claims what the file cannot hold."""
    body = np.ascontiguousarray(xyz[:100], "<f4").tobytes()
    buf = io.BytesIO()  # an .npz of the points, named .npy
    np.savez(buf, points=xyz[:100])
    ply = "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\n" \
          "property float z\nend_header\n"
    return {
        "empty.npy": b"",
        "npz.npy": buf.getvalue(),
        "points1e12.pcd": _pcd_header("x y z", "4 4 4", "1 1 1", "1000000000000") + body,
        "points-1e12.pcd": _pcd_header("x y z", "4 4 4", "1 1 1", "1e12") + body,
        "size2.pcd": _pcd_header("x y z", "2 2 2", "1 1 1", "100") + body,
        "count1e9.pcd": _pcd_header("x y z", "4 4 4", "1000000000 1 1", "100") + body,
        "vertex-5.ply": ply.format(-5).encode() + body,
        "vertex1e12.ply": ply.format(1_000_000_000_000).encode() + body,
    }


def _good_file(path: Path, xyz: np.ndarray) -> None:
    if path.suffix == ".npy":
        np.save(path, xyz)
    elif path.suffix == ".pcd":
        path.write_bytes(_pcd_header("x y z", "4 4 4", "1 1 1", str(len(xyz))) + xyz.astype("<f4").tobytes())
    else:
        write_open3d(path, {"xyz": xyz})


@pytest.mark.parametrize("bad", list(_bad_files(np.zeros((100, 3), np.float32))))
def test_one_bad_file_among_good_ones_is_an_unreadable_scan(tmp_path: Path, cloud: dict, bad: str,
                                                            caplog: pytest.LogCaptureFixture) -> None:
    """[good, BAD, good]: BAD is a one-line DatasetError of the reader and an empty scan flagged
    'unreadable' in the sequence; the good scans read in full around it."""
    from caelo_graph.io.folders import FolderSequence, read_scan_file

    ext = Path(bad).suffix
    xyz = cloud["xyz"]
    _good_file(tmp_path / f"000000{ext}", xyz)
    (tmp_path / f"000001{ext}").write_bytes(_bad_files(xyz)[bad])
    _good_file(tmp_path / f"000002{ext}", xyz[::-1])
    with pytest.raises(DatasetError) as err:
        read_scan_file(tmp_path / f"000001{ext}")
    assert "\n" not in str(err.value) and f"000001{ext}" in str(err.value)
    scans = list(FolderSequence(tmp_path))
    assert [s.flags for s in scans] == [(), ("unreadable",), ()]
    assert scans[1].points.shape == (0, 3)
    np.testing.assert_array_equal(scans[0].points, xyz.astype(np.float64))
    np.testing.assert_array_equal(scans[2].points, xyz[::-1].astype(np.float64))
    assert "000001" in caplog.text and "unreadable" in caplog.text


def test_open3d_path_refuses_a_lying_header_too(tmp_path: Path) -> None:
    """The Open3D reader (the fallback, and ``fast=False``) checks the header before Open3D sees
    it; a type Open3D refuses is a one-line error, not Open3D's RuntimeError."""
    bad = _bad_files(np.zeros((100, 3), np.float32))
    for name in ("points1e12.pcd", "vertex1e12.ply", "count1e9.pcd"):
        (tmp_path / name).write_bytes(bad[name])
        with pytest.raises(DatasetError, match=r"header claims \d+ points"):
            read_open3d(tmp_path / name)
        with pytest.raises(DatasetError, match=r"header claims \d+ points"):
            read_point_cloud(tmp_path / name, fast=False)
    (tmp_path / "size2.pcd").write_bytes(bad["size2.pcd"])
    with pytest.raises(DatasetError, match="TYPE F SIZE 2 is not a PCD type"):
        read_open3d(tmp_path / "size2.pcd")


_PEAK_SCRIPT = r"""
import json, resource, sys
import numpy as np, open3d  # noqa: F401  (imported before the baseline)
from caelo_graph.errors import DatasetError
from caelo_graph.io.pointclouds import read_open3d, read_point_cloud

def vm_bytes():
    for line in open("/proc/self/status"):
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024

# A safety net only: a reader that allocated what the header claims fails here rather than
# taking the machine's memory; the test's bound on the peak is far below it.
resource.setrlimit(resource.RLIMIT_AS, (vm_bytes() + (3 << 30), resource.RLIM_INFINITY))
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
out = {}
for path in sys.argv[1:]:
    for name, read in (("fast", read_point_cloud), ("open3d", read_open3d)):
        try:
            read(path)
            out[f"{path} {name}"] = "read"
        except DatasetError as err:
            out[f"{path} {name}"] = "DatasetError: " + str(err)
        except BaseException as err:
            out[f"{path} {name}"] = type(err).__name__
out["grown_kb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base
print(json.dumps(out))
"""


def test_lying_headers_are_refused_without_allocating_them(tmp_path: Path, cloud: dict) -> None:
    """A 424-byte ascii PCD claiming 500 million points and a 16 kB big-endian PLY claiming a
    billion vertices (each once cost > 5 GB): refused by both readers, the peak memory of the
    process grows by < 300 MB."""
    import json
    import subprocess
    import sys

    lines = "".join(f"{x:.3f} {y:.3f} {z:.3f}\n" for x, y, z in cloud["xyz"][:20])
    pcd = tmp_path / "ascii.pcd"
    pcd.write_bytes(_pcd_header("x y z", "4 4 4", "1 1 1", "500000000", "ascii") + lines.encode())
    pcd.write_bytes(pcd.read_bytes()[:424])
    ply = tmp_path / "big.ply"
    head = b"ply\nformat binary_big_endian 1.0\nelement vertex 1000000000\nproperty float x\nproperty float y\n" \
           b"property float z\nend_header\n"
    ply.write_bytes(head + cloud["xyz"].astype(">f4").tobytes()[: 16_000 - len(head)])
    assert pcd.stat().st_size == 424 and ply.stat().st_size == 16_000
    run = subprocess.run([sys.executable, "-c", _PEAK_SCRIPT, str(pcd), str(ply)], capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    for path, n in ((pcd, 500000000), (ply, 1000000000)):
        for reader in ("fast", "open3d"):
            assert out[f"{path} {reader}"].startswith(f"DatasetError: {path}: header claims {n} points"), out
    assert out["grown_kb"] < 300_000, out


@pytest.mark.parametrize("name,kind,scale", [("t", "F", 1.0), ("time", "F", 1e6), ("t", "U", 1e9),
                                             ("offset_time", "U", 1e9), ("timestamp", "F", 1.0)])
def test_pcd_and_ply_time_fields_become_seconds_from_the_start(tmp_path: Path, name: str, kind: str,
                                                               scale: float) -> None:
    """A time field of any name and unit reads as float32 seconds (0 .. 0.1 s), on both readers;
    an absolute float stamp (``timestamp``: epoch seconds, float64) from the earliest point."""
    n = 50
    t = np.linspace(0.0, 0.1, n)
    size = 8 if name == "timestamp" else 4
    tdt = {"F": f"<f{size}", "U": "<u4"}[kind]
    rec = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), (name, tdt)])
    pts = np.zeros(n, rec)
    pts["x"] = np.arange(n)
    pts[name] = (1.7e9 + t) if name == "timestamp" else np.round(t * scale) if kind == "U" else t * scale
    header = (f"FIELDS x y z intensity {name}\nSIZE 4 4 4 4 {size}\nTYPE F F F F {kind}\nCOUNT 1 1 1 1 1\n"
              f"WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA binary\n")
    path = tmp_path / "timed.pcd"
    path.write_bytes(pcd_bytes(header, pts.tobytes()))
    cols = read_point_cloud(path)
    assert cols.time is not None and cols.time.dtype == np.float32
    np.testing.assert_allclose(cols.time, t, atol=1e-6)
    ply_type = {"<f4": "float", "<f8": "double", "<u4": "uint"}[tdt]
    props = [("float", "x"), ("float", "y"), ("float", "z"), ("float", "intensity"), (ply_type, name)]
    ply = tmp_path / "timed.ply"
    ply.write_bytes(ply_bytes("binary_little_endian", props, n, pts.tobytes()))
    np.testing.assert_allclose(read_point_cloud(ply).time, t, atol=1e-6)
    no_time = tmp_path / "plain.pcd"
    no_time.write_bytes(pcd_bytes(header.replace(f" {name}\n", " ring\n"), pts.tobytes()))
    assert read_point_cloud(no_time).time is None
