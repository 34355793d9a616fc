"""The command line: instant --help, each command's own parser, eval on files, one-line errors
with a non-zero exit code."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.io.kitti import SAMPLE_ROOT
from caelo_graph.io.poses import write_kitti_poses

CLI = [sys.executable, "-m", "caelo_graph.cli"]


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, cwd=cwd, timeout=600)


def test_help_imports_nothing_heavy() -> None:
    code = (
        "import sys; from caelo_graph import cli; "
        "cli.build_parser().format_help(); "
        "print(sorted(m for m in ('torch', 'open3d', 'gtsam', 'matplotlib') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    res = run_cli("--help")
    assert res.returncode == 0 and "odom" in res.stdout and "examples:" in res.stdout


def test_top_level_help_builds_no_command() -> None:
    # `caelo-graph --help` lists the commands from the registry: no command module (nor numpy,
    # nor the config) is imported for it; naming a command imports that one only.
    code = (
        "import sys; from caelo_graph import cli\n"
        "for argv in (['--help'], ['eval', '--help']):\n"
        "    try:\n"
        "        cli.main(argv)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "    print(sorted(m for m in sys.modules if m.startswith('caelo_graph.commands.') or m in ('numpy', 'yaml')),"
        " file=sys.stderr)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    top, named = res.stderr.strip().splitlines()[-2:]
    assert top == "['caelo_graph.commands.options']"
    assert named == "['caelo_graph.commands.common', 'caelo_graph.commands.evaluate', 'caelo_graph.commands.options']"
    assert "odom" in res.stdout and "examples:" in res.stdout


@pytest.mark.parametrize("name", ["odom", "dump-config", "eval", "match", "compare", "synth", "train", "merge"])
def test_each_command_owns_its_parser_and_shows_examples(name: str, capsys: pytest.CaptureFixture) -> None:
    from caelo_graph import cli

    assert list(cli.COMMANDS) == ["odom", "dump-config", "eval", "match", "compare", "synth", "train", "merge"]
    module = cli.command_module(name)
    assert callable(module.add_parser) and callable(module.run)
    with pytest.raises(SystemExit) as done:
        cli.main([name, "--help"])
    out = capsys.readouterr().out
    assert done.value.code == 0 and out.startswith(f"usage: caelo-graph {name} ")
    assert f"\nexamples:\n  caelo-graph {name} " in out
    assert "caelo-graph[" not in out  # the extras install from the checkout: pip install '.[ray]'


def test_the_shared_options_are_the_same_in_every_command() -> None:
    from caelo_graph import cli
    from caelo_graph.commands.options import config_argument

    def option(name: str, flag: str):
        sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
        return next(a for a in sub.choices[name]._actions if flag in a.option_strings)

    for flag, kind in (("--config", "_StoreAction"), ("--set", "_AppendAction")):
        got = {(a.type, a.metavar, repr(a.default), type(a).__name__)
               for a in (option(name, flag) for name in ("odom", "dump-config", "match", "compare", "synth", "train"))}
        assert len(got) == 1 and next(iter(got))[3] == kind, got
    assert option("train", "--config").type is config_argument
    for flag in ("--dataloader", "--topic", "--sensor"):  # odom's input options, as dump-config's
        a, b = option("odom", flag), option("dump-config", flag)
        assert (a.choices, a.help) == (b.choices, b.help)
    ray = {name: option(name, "--ray") for name in ("odom", "match", "train")}
    assert {(a.nargs, a.const, a.metavar) for a in ray.values()} == {("?", "local", "ADDRESS")}


def test_dump_config_takes_kiss_icps_dataloader_names(tmp_path: Path) -> None:
    # generic = folder, as in odom: an empty folder read as a folder of scans is refused so.
    res = run_cli("dump-config", str(tmp_path), "--dataloader", "generic")
    assert res.returncode == 2 and res.stderr.count("\n") == 1
    assert "scan files" in res.stderr and "invalid choice" not in res.stderr


def test_eval_json_on_sample_ground_truth(tmp_path: Path) -> None:
    gt = SAMPLE_ROOT / "poses" / "00.txt"
    res = run_cli("eval", str(gt), str(gt), "--json")
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    for key in ("t_err_pct", "r_err_deg_per_100m", "segments", "ate_m", "rte_mean_m", "rre_mean_deg",
                "rre_geodesic_mean_deg", "success_pct", "endpoint_drift_pct"):
        assert key in d
    assert d["ate_m"] < 1e-9 and d["success_pct"] == 100.0 and d["segments"] == 0
    assert "no devkit segment fits" in d["note"]


def test_eval_different_lengths_is_one_line_error(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    write_kitti_poses(a, np.stack([se3.random_pose(rng) for _ in range(5)]))
    write_kitti_poses(b, np.stack([se3.random_pose(rng) for _ in range(4)]))
    res = run_cli("eval", str(a), str(b))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "a.txt" in lines[0] and "b.txt" in lines[0] and "Traceback" not in res.stderr


@pytest.mark.parametrize("args, words", [
    (["odom", "--kitti-root", "/nonexistent"], "KITTI root not found"),
    (["odom", "--seq", "42"], "sequence '42' not found (available: 00)"),
    (["odom", "--set", "matching.bogus=1"], "unknown config key 'matching.bogus'"),
    (["odom", "--frames", "a:b"], "--frames expects integers"),
])
def test_bad_odom_input_is_one_line_error(tmp_path: Path, args: list[str], words: str) -> None:
    res = run_cli(*args, "--out", str(tmp_path / "out"))
    assert res.returncode == 2
    err = [ln for ln in res.stderr.strip().splitlines() if "error" in ln]
    assert len(err) == 1 and words in err[0], res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
@pytest.mark.parametrize("root, words", [("/nonexistent", "KITTI root not found"), (None, "no sequences to train on")])
def test_train_without_scans_is_one_line_error(tmp_path: Path, root: str | None, words: str) -> None:
    res = run_cli("train", "cae2d", "--kitti-root", root or str(tmp_path), "--out", str(tmp_path / "run"))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0]
    assert not (tmp_path / "run").exists()


# ----------------------------------------------------------------------------------------------
# Bundled configs by name, KISS-ICP's flags, a root of several sequences
# ----------------------------------------------------------------------------------------------
def test_config_by_name_is_the_bundled_file(tmp_path: Path) -> None:
    import yaml

    res = run_cli("dump-config", "--config", "fast", cwd=tmp_path)  # no fast.yaml in the cwd
    assert res.returncode == 0, res.stderr
    assert yaml.safe_load(res.stdout)["detection"]["max_keypoints"] == 256
    (tmp_path / "fast").write_text("detection:\n  max_keypoints: 77\n")  # a user's file wins
    res = run_cli("dump-config", "--config", "fast", cwd=tmp_path)
    assert yaml.safe_load(res.stdout)["detection"]["max_keypoints"] == 77
    res = run_cli("dump-config", "--config", "fastest", cwd=tmp_path)
    assert res.returncode == 2 and "bundled: default, fast" in res.stderr


def _odom_args(*argv: str):
    from caelo_graph import cli
    from caelo_graph.commands.odom import resolve_kiss_flags

    args = cli.build_parser().parse_args(["odom", *argv])
    resolve_kiss_flags(args)
    return args


def test_kiss_icps_flags_are_aliases(tmp_path: Path) -> None:
    a = _odom_args(str(tmp_path), "-v", "-n", "100", "-j", "50", "--dataloader", "generic")
    assert (a.viz, a.frames, a.dataloader, a.path) == ("spawn", "50:150", "folder", str(tmp_path))
    a = _odom_args("--visualize", "--n-scans", "7", "--dataloader", "mcap", "--sequence", "07")
    assert (a.viz, a.frames, a.dataloader, a.seq) == ("spawn", "0:7", "rosbag", ["07"])
    a = _odom_args("-v", str(tmp_path), "--jump", "3", "-s", "00")  # -v takes no FILE
    assert (a.viz, a.path, a.frames, a.seq) == ("spawn", str(tmp_path), "3:", ["00"])
    a = _odom_args("-s", "07", str(tmp_path))  # PATH after -s (which takes several) is the PATH
    assert (a.seq, a.path) == (["07"], str(tmp_path))
    assert _odom_args("--viz", "x.rrd").viz == "x.rrd"
    res = run_cli("odom", "-j", "5", "--frames", "0:3", "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and "not both" in res.stderr and not (tmp_path / "o").exists()


def _two_sequence_root(tmp_path: Path) -> Path:
    root = tmp_path / "kitti"
    for s in ("00", "05"):
        (root / "sequences").mkdir(parents=True, exist_ok=True)
        (root / "sequences" / s).symlink_to(SAMPLE_ROOT / "sequences" / "00", target_is_directory=True)
    return root


@pytest.mark.parametrize("how", ["--kitti-root", "PATH"])
def test_a_root_of_several_sequences_needs_seq(tmp_path: Path, how: str) -> None:
    root = _two_sequence_root(tmp_path)
    where = ["--kitti-root", str(root)] if how == "--kitti-root" else [str(root)]
    res = run_cli("odom", *where, "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    err = [ln for ln in res.stderr.splitlines() if "error" in ln]
    assert len(err) == 1 and "holds 2 sequences (00 05)" in err[0] and "--seq" in err[0]
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------------------------
# What a run writes beside its poses: ground truth, the map's frame, keypoint counts
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sample_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("odom") / "run"
    res = run_cli("odom", "--frames", "4:8", "--out", str(out), "--no-progress")
    assert res.returncode == 0, res.stderr
    return out, res


@pytest.mark.slow
def test_ground_truth_of_the_frames_run_in_the_frame_of_the_poses(sample_run) -> None:
    from caelo_graph.io.poses import read_kitti_poses, read_tum_poses

    out, _ = sample_run
    gt_file = read_kitti_poses(SAMPLE_ROOT / "poses" / "00.txt")[4:8]
    est = read_kitti_poses(out / "poses.txt")
    gt = read_kitti_poses(out / "gt_kitti.txt")
    assert len(gt) == len(est) == 4
    np.testing.assert_allclose(gt, est[0] @ np.linalg.inv(gt_file[0]) @ gt_file, atol=1e-12)
    np.testing.assert_allclose(gt[0], est[0], atol=1e-12)  # the same world as poses.txt
    stamps, gt_tum = read_tum_poses(out / "gt_tum.txt")
    np.testing.assert_array_equal(stamps, read_tum_poses(out / "poses_tum.txt")[0])
    np.testing.assert_allclose(gt_tum[:, :3, 3], gt[:, :3, 3], atol=1e-12)
    np.testing.assert_allclose(gt_tum, gt, atol=1e-6)  # KITTI's rotations are orthonormal to ~1e-7
    m = json.loads((out / "metrics.json").read_text())
    assert m["ground_truth"]["kitti"] == "gt_kitti.txt" and m["ground_truth"]["frames"] == 4
    res = run_cli("eval", str(out / "gt_tum.txt"), str(out / "poses_tum.txt"), "--json")
    # metrics.json's ATE is on KITTI's own frame; moving the GT onto poses.txt's frame with a
    # G_0 that is orthonormal only to ~1e-7 moves the ATE by that much of itself
    assert abs(json.loads(res.stdout)["ate_m"] - m["ate_m"]) < 1e-6


@pytest.mark.slow
def test_map_is_in_the_frame_of_the_poses(sample_run) -> None:
    from scipy.spatial import cKDTree

    from caelo_graph.io.kitti import KittiSequence
    from caelo_graph.io.maps import read_ply_points

    out, _ = sample_run
    m = json.loads((out / "metrics.json").read_text())
    assert m["pose_frame"] == "camera" and "camera" in m["map"]["frame"] and "poses.txt" in m["map"]["frame"]
    header = (out / "map.ply").read_bytes().split(b"end_header")[0].decode()
    assert f"comment frame: {m['map']['frame']}" in header
    seq = KittiSequence(SAMPLE_ROOT, "00", frames=slice(4, 8))
    first = seq[0].points
    in_camera = first @ seq.Tr[:3, :3].T + seq.Tr[:3, 3]  # scan 0 in camera 0 of scan 0
    tree = cKDTree(read_ply_points(out / "map.ply"))
    assert np.median(tree.query(in_camera)[0]) < 0.15  # within a 0.2 m voxel of the map
    assert np.median(tree.query(first)[0]) > 1.0  # not the LiDAR frame


@pytest.mark.slow
def test_keypoints_per_frame_in_metrics_and_summary(sample_run) -> None:
    out, res = sample_run
    kp = json.loads((out / "metrics.json").read_text())["keypoints_per_frame"]
    assert 0 < kp["min"] <= kp["median"] <= kp["max"] <= 1024  # detection.max_keypoints
    assert f"keypoints per frame: min {kp['min']}, median {kp['median']:g}, max {kp['max']}" in res.stdout


def test_keypoint_counts_read_each_frames_front_end() -> None:
    from types import SimpleNamespace

    from caelo_graph.runs.outputs import KeypointCounts

    counts = KeypointCounts()
    for n in (5, 0, 9, 7):
        counts.record({"odometry": SimpleNamespace(prev=SimpleNamespace(keypoints=np.zeros((n, 3))))})
    assert counts.summary() == {"min": 0, "median": 6.0, "max": 9, "mean": 5.25, "frames_without": 1}


# ----------------------------------------------------------------------------------------------
# eval: stamps, alignment, plot; files that are not pose files
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_eval_pairs_tum_by_stamp_and_plots(tmp_path: Path, sample_run) -> None:
    out, _ = sample_run
    few = tmp_path / "few.tum"
    few.write_text("".join((out / "poses_tum.txt").read_text().splitlines(keepends=True)[::2]))
    png = tmp_path / "ate.png"
    res = run_cli("eval", str(out / "gt_tum.txt"), str(few), "--align", "sim3", "--plot", str(png))
    assert res.returncode == 0, res.stderr
    assert "Sim3-aligned" in res.stdout and "2 of 4 ground-truth and 2 estimated poses" in res.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    before = png.read_bytes()
    res = run_cli("eval", str(out / "gt_tum.txt"), str(few), "--plot", str(png))
    assert res.returncode == 2 and "--overwrite" in res.stderr and png.read_bytes() == before
    res = run_cli("eval", str(out / "gt_tum.txt"), str(few), "--plot", str(few))
    assert res.returncode == 2 and "one of the pose files read" in res.stderr
    assert few.read_text().count("\n") == 2


def test_eval_refuses_a_device_in_one_line() -> None:
    res = run_cli("eval", str(SAMPLE_ROOT / "poses" / "00.txt"), "/dev/zero")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "/dev/zero: not a regular file" in lines[0]
