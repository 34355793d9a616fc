"""Ring geometry from the data (``--sensor auto``): beams, elevations and columns of real scans.

The bundled KITTI sample, decimated laser by laser (ids from the unwrapped azimuth), must give 64,
32 and 16 beams; the real single frames of 12 sensors (../shared, marked ``shared``) their true
beam counts (the README's models); the Luminar bag (a raster, not a ring) a one-line refusal.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from caelo_graph.io.kitti import KittiSequence, SAMPLE_ROOT, SAMPLE_SEQUENCE
from caelo_graph.io.ring_geometry import (
    NotARingError,
    RingGeometry,
    estimate_ring_geometry,
    fill_gaps,
    kitti_laser_ids,
)
from caelo_graph.types import Scan

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real_sensors"
NEBULA = REAL / "nebula_single_frames"

#: True beam counts of the nebula frames (the sensors' data sheets; README of the folder).
NEBULA_BEAMS = {
    "vlp16": 16, "xt16": 16, "vlp32": 32, "xt32": 32, "xt32m": 32, "40p": 40, "64": 64, "qt64": 64,
    "vls128": 128, "ot128": 128, "qt128": 128, "at128": 128,
}
#: Frames whose beam count the elevation histogram does not recover: beams with no returns at the
#: edge of the field of view (40p: -19 and -25 deg; qt128: the lower half), beams that share
#: elevations (ot128), a beam of 3 points (qt64), and a mirror scanner whose rows tilt (at128).
NOT_RECOVERED = {
    "40p": "the two lowest beams have no returns",
    "qt64": "the lowest beam has 3 returns",
    "qt128": "the lower beams have no returns",
    "ot128": "channels share elevations",
    "at128": "a rotating-mirror scanner: rows tilt with azimuth",
}


def _scan(points: np.ndarray, ring: np.ndarray | None = None) -> Scan:
    p = np.asarray(points, np.float64)
    return Scan(0, 0.0, p, np.zeros(len(p), np.float32), ring=ring)


def _sample_scans(every: int) -> list[Scan]:
    seq = KittiSequence(SAMPLE_ROOT, SAMPLE_SEQUENCE)
    out = []
    for i in range(3):
        p = seq[i].points
        keep = kitti_laser_ids(p) % every == 0
        out.append(_scan(p[keep]))
    return out


def test_kitti_laser_ids_find_the_64_lasers_of_the_sample() -> None:
    p = KittiSequence(SAMPLE_ROOT, SAMPLE_SEQUENCE)[0].points
    ids = kitti_laser_ids(p)
    assert ids.max() + 1 == 64
    # each laser is one elevation band: the lasers' median elevations fall from the first to the last
    elev = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    med = np.array([np.median(elev[ids == k]) for k in range(64)])
    assert med[0] > 2.0 and med[-1] < -22.0
    assert np.sum(np.diff(med) > 0) <= 4  # the HDL-64E stores its two blocks nearly in order


@pytest.mark.parametrize("every, beams", [(1, 64), (2, 32), (4, 16)])
def test_beam_decimated_kitti_gives_its_beam_count(every: int, beams: int) -> None:
    g = estimate_ring_geometry(_sample_scans(every))
    assert g.beams == beams
    assert g.source == "azimuth turns"
    assert 1800 <= g.cols <= 2200  # the HDL-64E: ~2000 returns a laser and turn at 10 Hz
    assert g.elevations_deg[0] > 2.0 and g.elevations_deg[-1] < -20.0


def test_histogram_rows_and_columns_of_an_ideal_ring() -> None:
    """A 24-beam ring at -12..+11 deg in 1 deg steps, points shuffled, with 0.25 deg columns, one beam dead:
    24 beams (the dead one filled), 1440 columns, the elevations to 0.01 deg."""
    rng = np.random.default_rng(0)
    elev = np.deg2rad(np.arange(-12.0, 12.0, 1.0))
    az = np.deg2rad(np.arange(0, 360, 0.25))
    e, a = np.meshgrid(np.delete(elev, 7), az, indexing="ij")
    r = rng.uniform(2, 40, e.shape)
    pts = np.stack([r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)], -1).reshape(-1, 3)
    g = estimate_ring_geometry([_scan(rng.permutation(pts))])
    assert g.beams == 24 and g.filled == 1 and g.cols == 1440
    np.testing.assert_allclose(g.elevations_deg, np.rad2deg(elev)[::-1], atol=0.01)
    assert g.uniform


def test_fill_gaps_inserts_only_regular_gaps() -> None:
    e = np.array([0.0, 1.0, 2.0, 4.0, 5.0, 6.0])
    filled, n = fill_gaps(e)
    assert n == 1 and np.allclose(filled, np.arange(7.0))
    uneven = np.array([0.0, 1.0, 2.0, 4.0, 7.0, 8.0])  # sides differ: not one missing beam
    assert fill_gaps(uneven)[1] == 0


def test_ring_field_counts_beams_without_returns() -> None:
    """Ids 1..15 present (beam 0 dead): 16 beams, from the ring field."""
    rng = np.random.default_rng(1)
    ids = np.repeat(np.arange(1, 16), 500)
    e = np.deg2rad(-15.0 + 2.0 * ids)
    a = rng.uniform(-np.pi, np.pi, len(ids))
    pts = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1) * 5.0
    g = estimate_ring_geometry([_scan(pts, ids.astype(np.int32))])
    assert g.beams == 16 and g.source == "ring field" and g.filled == 1


def test_projection_sets_give_a_valid_config() -> None:
    from caelo_graph.config import load_config

    g = RingGeometry(16, tuple(np.linspace(15, -15, 16)), 1800, "elevation histogram")
    cfg = load_config(None, g.projection_sets())
    p = cfg.projection
    assert (p.beams, p.rows, p.cols, p.crop_rows, p.crop_cols) == (16, 18, 1800, 16, 1792)
    assert p.fov_up_deg == 15.0 and p.fov_down_deg == -15.0


def test_too_few_points_is_one_line() -> None:
    from caelo_graph.errors import DatasetError

    with pytest.raises(DatasetError, match="too few to infer"):
        estimate_ring_geometry([_scan(np.ones((10, 3)))])


@pytest.mark.shared
@pytest.mark.parametrize("model", sorted(NEBULA_BEAMS))
def test_real_single_frames_give_their_beam_count(model: str) -> None:
    if not NEBULA.is_dir():
        pytest.skip("../shared/data/real_sensors is absent")
    if model in NOT_RECOVERED:
        pytest.xfail(NOT_RECOVERED[model])
    from caelo_graph.io.pointclouds import read_point_cloud

    cols = read_point_cloud(NEBULA / f"{model}.pcd")
    p = cols.xyzi[:, :3]
    fin = np.isfinite(p).all(axis=1)
    ring = None if cols.ring is None else cols.ring[fin]
    g = estimate_ring_geometry([_scan(p[fin], ring)])
    assert g.beams == NEBULA_BEAMS[model]


@pytest.mark.shared
def test_luminar_raster_is_refused_in_one_line() -> None:
    bag = REAL / "luminar_ros1" / "luminar.bag"
    if not bag.is_file():
        pytest.skip("../shared/data/real_sensors is absent")
    from caelo_graph.io.bags import BagSequence

    with pytest.raises(NotARingError, match="not a spinning LiDAR ring") as err:
        estimate_ring_geometry(iter(BagSequence(bag)), name="luminar")
    assert "\n" not in str(err.value)


@pytest.mark.shared
def test_real_xt32_indoor_is_a_uniform_ring() -> None:
    """The handheld XT32 (no ring field, ranges cropped to 3-16 m): 1 deg rows, 2000 columns."""
    folder = REAL / "hilti2023_xt32" / "clouds"
    if not folder.is_dir():
        pytest.skip("../shared/data/real_sensors is absent")
    from caelo_graph.io.folders import FolderSequence

    g = estimate_ring_geometry(iter(FolderSequence(folder)))
    assert g.uniform and g.cols == 2000
    assert abs(g.elevations_deg[0] - 15.0) < 0.2
    steps = -np.diff(g.elevations_deg)
    assert np.allclose(steps, 1.0, atol=0.05)


@pytest.mark.shared
def test_dump_config_prints_the_ring_inferred_from_a_folder(tmp_path: Path) -> None:
    """dump-config PATH on the XT32 folder: the inferred ring in comments and in the projection."""
    import argparse

    import yaml

    from caelo_graph.commands.dump_config import resolved_yaml

    folder = REAL / "hilti2023_xt32" / "clouds"
    if not folder.is_dir():
        pytest.skip("../shared/data/real_sensors is absent")
    text = resolved_yaml(argparse.Namespace(config=None, set=[], sensor=None, path=str(folder),
                                            dataloader=None, topic=None))
    assert "# ring inferred from" in text and "source: elevation histogram" in text
    proj = yaml.safe_load(text)["projection"]
    assert proj["cols"] == 2000 and proj["beams"] == 28 and abs(proj["fov_up_deg"] - 14.93) < 0.05
    preset = resolved_yaml(argparse.Namespace(config=None, set=[], sensor="VLP-16", path=str(folder),
                                              dataloader=None, topic=None))
    assert "# ring inferred" not in preset and yaml.safe_load(preset)["projection"]["beams"] == 16


@pytest.mark.shared
def test_odom_refuses_a_raster_before_the_first_frame(tmp_path: Path) -> None:
    import subprocess
    import sys

    bag = REAL / "luminar_ros1" / "luminar.bag"
    if not bag.is_file():
        pytest.skip("../shared/data/real_sensors is absent")
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "caelo_graph.cli", "odom", str(bag), "--out", str(out),
                          "--no-progress"], capture_output=True, text=True, timeout=300)
    assert run.returncode != 0
    lines = [ln for ln in run.stderr.splitlines() if "error" in ln]
    assert len(lines) == 1 and "not a spinning LiDAR ring" in lines[0]
    assert not out.exists()


@pytest.mark.parametrize("every", [1, 2, 4])
def test_street_scans_keep_the_street_thresholds(every: int) -> None:
    """The KITTI sample at 64/32/16 beams is a street (90% range > 18 m): no threshold is scaled,
    so --sensor auto on KITTI-like scans keeps the HDL-64E defaults."""
    g = estimate_ring_geometry(_sample_scans(every))
    assert g.scene_range_m > 18.0
    assert g.scene_scale == 1.0 and g.scale_sets() == []


def test_a_small_scene_scales_every_metric_threshold() -> None:
    """The sample shrunk 4x about the sensor (a street made a room): the scene range is a quarter,
    and the minimum keypoint range, the RANSAC and ICP thresholds are scaled by it, the motion gate
    is off, the 3D encoder is Table 2's; the sets are a valid config."""
    from caelo_graph.config import load_config

    street = estimate_ring_geometry(_sample_scans(1))
    room = estimate_ring_geometry([_scan(s.points / 4.0) for s in _sample_scans(1)])
    assert room.scene_range_m == pytest.approx(street.scene_range_m / 4.0, rel=1e-6)
    s = room.scene_scale
    assert 0.1 < s < 0.5
    cfg = load_config(None, room.scale_sets())
    assert cfg.detection.min_range_m == pytest.approx(10.0 * s, rel=1e-3)
    assert cfg.matching.inlier_threshold_m == pytest.approx(1.0 * s, rel=1e-3)
    assert cfg.registration.initial_threshold_m == pytest.approx(1.0 * s, rel=1e-3)
    assert cfg.registration.min_threshold_m == pytest.approx(0.1 * s, rel=1e-3)
    assert cfg.matching.max_step_change_m == cfg.matching.max_step_change_deg == 0  # no car's gate in a room
    assert cfg.model.cae3d == "cae3d.pt"  # the Table 2 encoder: the distilled one saw streets only
    assert room.as_dict()["scale_sets"] == room.scale_sets()


class _Frames(list):
    """A list of scans with the attributes :func:`caelo_graph.sensors.infer_ring` reads."""

    name = "frames"


def _infer(scans: list[Scan], sensor: str | None = "auto") -> tuple[dict, object]:
    from types import SimpleNamespace

    from caelo_graph.sensors import infer_ring

    args = SimpleNamespace(sensor=sensor)
    return infer_ring(_Frames(scans), args), args


def test_a_ring_that_matches_a_preset_keeps_the_preset() -> None:
    """The sample's 64 lasers (fov 2.8..-23.6 deg measured) are the HDL-64E: its 69 x 1800 ring,
    not the ~2013 columns the azimuth steps give; 32 of them match no preset and keep what was
    inferred."""
    from caelo_graph.sensors import matching_preset, projection_overrides

    ring, args = _infer(_sample_scans(1))
    assert ring["preset"] == "HDL-64E"
    assert args.ring_sets[: len(projection_overrides("HDL-64E"))] == projection_overrides("HDL-64E")
    ring32, args32 = _infer(_sample_scans(2))
    assert ring32["preset"] is None and "projection.beams=32" in args32.ring_sets
    assert matching_preset(16, 15.0, -15.0) == "VLP-16"
    assert matching_preset(16, 15.0, -18.5) is None
    assert matching_preset(64, 22.5, -22.5) == "OS1-64"


def test_unordered_points_of_a_full_turn_fall_back_to_the_default_ring() -> None:
    """The sample's points shuffled (no file order, no sharp rows: the HDL-64E's per-laser
    calibration) still cover a full turn: the default ring with a warning, not a refusal; the
    same points cut to a third of a turn (a raster's field of view) are refused."""
    rng = np.random.default_rng(0)
    shuffled = [_scan(s.points[rng.permutation(len(s.points))]) for s in _sample_scans(1)]
    ring, args = _infer(shuffled)
    assert ring["preset"] == "HDL-64E" and args.sensor == "HDL-64E"

    def third(p: np.ndarray) -> np.ndarray:
        return p[np.abs(np.arctan2(p[:, 1], p[:, 0])) < np.pi / 3]

    with pytest.raises(NotARingError):
        _infer([_scan(third(s.points)) for s in shuffled])


@pytest.mark.slow
def test_odom_runs_on_a_full_turn_without_sharp_rows(tmp_path: Path) -> None:
    """Unordered points of a full turn whose elevations are spread (no sharp beam rows): --sensor
    auto falls back to the HDL-64E ring with a warning, and the run goes on (it once raised
    KeyError while logging the inferred ring)."""
    import subprocess
    import sys

    rng = np.random.default_rng(0)
    scans = tmp_path / "scans"
    scans.mkdir()
    for i, scan in enumerate(KittiSequence(SAMPLE_ROOT, SAMPLE_SEQUENCE, slice(0, 2))):
        r = np.linalg.norm(scan.points, axis=1)
        az = np.arctan2(scan.points[:, 1], scan.points[:, 0])
        el = np.deg2rad(rng.uniform(-24.8, 2.0, len(r)))
        xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1)
        np.save(scans / f"{i:06d}.npy", xyz[rng.permutation(len(r))].astype(np.float32))
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "caelo_graph.cli", "odom", str(scans), "--out", str(out),
                          "--no-progress"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "no sharp beam rows found" in run.stderr and (out / "poses.txt").is_file()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frame_to_frame"]["motion_gate"] == "off: no stamps in the data"  # a folder has none


def test_sparse_rings_take_the_16_laser_cae2d() -> None:
    """The sample decimated to 16 lasers (inferred) and the VLP-16 preset take cae2d_16.pt, 32 lasers
    and the HDL-32E keep cae2d.pt; the user's --set model.cae2d wins; the shipped file loads and
    says it was trained on a 16-beam ring."""
    from types import SimpleNamespace

    from caelo_graph.commands.common import config_from_args
    from caelo_graph.models.loading import load_cae2d, resolve_weights

    _, args16 = _infer(_sample_scans(4))
    assert "model.cae2d=cae2d_16.pt" in args16.ring_sets
    assert config_from_args(SimpleNamespace(config=None, set=[], **vars(args16))).model.cae2d == "cae2d_16.pt"
    _, args32 = _infer(_sample_scans(2))
    assert not any(s.startswith("model.cae2d") for s in args32.ring_sets)

    def preset(name: str, *sets: str) -> str:
        return config_from_args(SimpleNamespace(config=None, sensor=name, set=list(sets))).model.cae2d

    assert preset("VLP-16") == "cae2d_16.pt" and preset("HDL-32E") == "cae2d.pt" == preset("HDL-64E")
    assert preset("VLP-16", "model.cae2d=./mine.pt") == "./mine.pt"
    import torch

    assert load_cae2d("cae2d_16.pt") is not None
    state = torch.load(resolve_weights("cae2d_16.pt"), weights_only=True)
    assert state["meta"]["ring"]["projection"]["beams"] == 16
