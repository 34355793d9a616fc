"""The command line never deletes or overwrites what it did not create, keeps finished work on
signals, and refuses bad values before the first frame (issue 10's table, row by row)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from caelo_graph.errors import OutputError
from caelo_graph.io.kitti import SAMPLE_ROOT
from caelo_graph.io.results import LOCK, MARKER, ResultsFolder
from caelo_graph.models.loading import WEIGHTS_DIR, resolve_weights

CLI = [sys.executable, "-m", "caelo_graph.cli"]
FAST = ["--frames", "0:3", "--no-progress"]


def run_cli(*args: str, cwd: Path | None = None, umask: int | None = None) -> subprocess.CompletedProcess:
    pre = (lambda: os.umask(umask)) if umask is not None else None
    return subprocess.run([*CLI, *args], capture_output=True, text=True, cwd=cwd, timeout=600, preexec_fn=pre)


def one_error_line(res: subprocess.CompletedProcess, words: str) -> None:
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    errors = [ln for ln in res.stderr.strip().splitlines() if "error" in ln]
    assert len(errors) == 1 and words in errors[0], res.stderr


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture()
def kitti_copy(tmp_path: Path) -> Path:
    """A writable copy of the bundled sample's KITTI tree."""
    root = tmp_path / "kitti"
    shutil.copytree(SAMPLE_ROOT, root)
    return root


# -- row 1, 2, 5: what --out may be ----------------------------------------------------------------
def test_existing_folder_with_user_files_is_refused_and_kept(tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("three years of work")
    (out / "sub").mkdir()
    (out / "sub" / "data.bin").write_bytes(b"\x00\x01")
    before = snapshot(out)
    res = run_cli("odom", *FAST, "--out", str(out))
    one_error_line(res, "holds files caelo-graph did not write")
    assert snapshot(out) == before and sorted(p.name for p in out.iterdir()) == ["sub", "thesis.tex"]


@pytest.mark.parametrize("where", ["root", "sequences", "parent"])
def test_out_at_or_above_the_data_is_refused(kitti_copy: Path, where: str) -> None:
    out = {"root": kitti_copy, "sequences": kitti_copy / "sequences", "parent": kitti_copy.parent}[where]
    before = snapshot(kitti_copy)
    res = run_cli("odom", "--kitti-root", str(kitti_copy), "--seq", "00", *FAST, "--out", str(out))
    one_error_line(res, "is an input of this run or a folder above one")
    assert snapshot(kitti_copy) == before


@pytest.mark.parametrize("kind", ["file", "dot", "unwritable"])
def test_bad_output_places_fail_before_the_first_frame(tmp_path: Path, kind: str) -> None:
    cwd = tmp_path / "work"
    cwd.mkdir()
    (cwd / "notes.txt").write_text("keep")
    out, words = {
        "file": (str(cwd / "notes.txt"), "is a file, not a folder"),
        "dot": (".", "holds files caelo-graph did not write"),
        # /proc refuses new folders even to root, so this is unwritable on every machine.
        "unwritable": ("/proc/caelo-graph-test/out", "cannot create the folder"),
    }[kind]
    t0 = time.perf_counter()
    res = run_cli("odom", *FAST, "--out", out, cwd=cwd)
    one_error_line(res, words)
    assert "odom: sequence" not in res.stderr  # refused before the odometry was even built
    assert (cwd / "notes.txt").read_text() == "keep" and sorted(p.name for p in cwd.iterdir()) == ["notes.txt"]
    assert time.perf_counter() - t0 < 60


def test_link_out_writes_into_its_target(tmp_path: Path) -> None:
    target = tmp_path / "target"
    target.mkdir()
    link = tmp_path / "link"
    link.symlink_to(target)
    res = run_cli("odom", *FAST, "--out", str(link))
    assert res.returncode == 0, res.stderr
    assert link.is_symlink() and (target / "poses.txt").is_file() and (target / MARKER).is_file()


# -- the normal run: marker, umask, weights, overwrite, latest --------------------------------------
def test_default_run_marks_its_folder_uses_the_umask_and_the_shipped_weights(tmp_path: Path) -> None:
    (tmp_path / "cae2d.pt").write_bytes(b"not weights")  # row 10: must not replace the shipped file
    res = run_cli("odom", *FAST, cwd=tmp_path, umask=0o002)
    assert res.returncode == 0, res.stderr
    runs = [p for p in (tmp_path / "results").iterdir() if p.name != "latest"]
    assert len(runs) == 1
    out = runs[0]
    assert (tmp_path / "results" / "latest").resolve() == out.resolve()
    marker = json.loads((out / MARKER).read_text())
    assert marker["state"] == "complete" and "poses.txt" in marker["files"]
    for name in marker["files"]:  # row 15: every output 0664 under umask 002 (mkstemp makes 0600)
        assert (out / name).stat().st_mode & 0o777 == 0o664, name
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["model"]["cae2d"] == str(WEIGHTS_DIR / "cae2d.pt")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["weights"]["cae2d"]["shipped"] is True
    import hashlib

    assert metrics["weights"]["cae3d"]["sha256"] == hashlib.sha256((WEIGHTS_DIR / "cae3d.pt").read_bytes()).hexdigest()


def test_overwrite_replaces_only_its_own_result(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert run_cli("odom", *FAST, "--out", str(out)).returncode == 0
    (out / "my_notes.md").write_text("mine")
    first = (out / "poses.txt").read_text()
    res = run_cli("odom", *FAST, "--out", str(out))
    one_error_line(res, "pass --overwrite")
    res = run_cli("odom", "--frames", "0:4", "--no-progress", "--out", str(out), "--overwrite")
    assert res.returncode == 0, res.stderr
    assert (out / "my_notes.md").read_text() == "mine"
    poses = (out / "poses.txt").read_text()
    assert poses != first and len(poses.splitlines()) == 4


def test_latest_is_replaced_only_when_it_is_our_link(tmp_path: Path) -> None:
    base = tmp_path / "results"
    base.mkdir()
    (base / "latest").write_text("a user's file called latest")
    res = run_cli("odom", *FAST, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert (base / "latest").read_text() == "a user's file called latest"
    assert "not a link caelo-graph made" in res.stderr


# -- row 4: concurrent runs ------------------------------------------------------------------------
def test_default_names_are_unique_within_one_second(tmp_path: Path) -> None:
    folders = [ResultsFolder.open(None, "00", base=tmp_path) for _ in range(3)]
    try:
        assert len({f.path for f in folders}) == 3
    finally:
        for f in folders:
            f.abandon()
    assert list(tmp_path.iterdir()) == []  # abandoned reservations leave nothing behind


def test_a_folder_being_written_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "run"
    holder = ResultsFolder.open(out, "00")
    try:
        with pytest.raises(OutputError, match="another caelo-graph run is writing into it"):
            ResultsFolder.open(out, "00")
        res = run_cli("odom", *FAST, "--out", str(out))
        one_error_line(res, "another caelo-graph run is writing into it")
    finally:
        holder.abandon()
    assert not out.exists()


def test_a_killed_runs_leftovers_do_not_block_the_folder(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / LOCK).write_text("12345\n")
    (out / ".caelo-graph-partial-12345").mkdir()
    folder = ResultsFolder.open(out, "00")
    (folder.staging() / "poses.txt").write_text("x\n")
    assert folder.commit("complete") == ["poses.txt"]
    assert not (out / ".caelo-graph-partial-12345").exists()


# -- row 7: signals keep the work done -------------------------------------------------------------
@pytest.mark.parametrize("signals", [[signal.SIGTERM], [signal.SIGINT, signal.SIGINT]])
def test_signals_write_the_frames_done_so_far(tmp_path: Path, signals: list[int]) -> None:
    # A drive far longer than the 3 s before the signal (the 20-frame sample can finish by then).
    frames = 300
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [*CLI, "odom", "--no-progress", "--out", str(out), "--backend", "none", "--seq", "synthetic",
         "--set", f"synthetic.frames={frames}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    assert proc.stderr is not None
    line = proc.stderr.readline()  # printed once the odometry is built, before the first frame
    assert "odom: sequence" in line, line
    time.sleep(3.0)
    for s in signals:
        proc.send_signal(s)
        time.sleep(0.3)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signals[0], stderr
    assert "wrote the" in stderr and "frames done so far" in stderr
    n = len((out / "poses.txt").read_text().splitlines())
    assert 1 <= n < frames
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == n and metrics["frame_to_frame"]["interrupted"] is True
    assert json.loads((out / MARKER).read_text())["state"] == "interrupted"


# -- row 9, 13: bad values before anything runs ---------------------------------------------------
def test_match_json_into_a_folder_is_refused(tmp_path: Path) -> None:
    res = run_cli("match", "--frames", "0:2", "--no-progress", "--json", str(tmp_path))
    one_error_line(res, "is a folder; give a file name")


@pytest.mark.parametrize("args, words", [
    (["--lr", "nan"], "--lr: must be a finite number > 0"),
    (["--lr", "-1"], "--lr: must be a finite number > 0"),
    (["--batch-size", "0"], "--batch-size: must be >= 1"),
])
def test_bad_train_options_are_refused(tmp_path: Path, args: list[str], words: str) -> None:
    res = run_cli("train", "cae2d", *args, "--out", str(tmp_path / "run"))
    assert res.returncode == 2 and "Traceback" not in res.stderr and words in res.stderr
    assert not (tmp_path / "run").exists()


def test_train_does_not_restart_over_a_checkpoint(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"earlier training")
    res = run_cli("train", "cae2d", "--out", str(run))
    one_error_line(res, "pass --resume")
    assert (run / "checkpoint.pt").read_bytes() == b"earlier training"


def test_weights_resolve_from_shipped_names_or_explicit_paths(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "cae2d.pt").write_bytes(b"junk")
    assert resolve_weights("cae2d.pt") == WEIGHTS_DIR / "cae2d.pt"
    assert resolve_weights("./cae2d.pt") == tmp_path / "cae2d.pt"
    assert resolve_weights(tmp_path / "cae2d.pt") == tmp_path / "cae2d.pt"
    from caelo_graph.errors import WeightsError

    with pytest.raises(WeightsError, match="not a shipped weights name"):
        resolve_weights("mine.pt")


def test_results_folder_refuses_inputs_even_through_links(tmp_path: Path) -> None:
    data = tmp_path / "data"
    (data / "sequences").mkdir(parents=True)
    alias = tmp_path / "alias"
    alias.symlink_to(data)
    with pytest.raises(OutputError, match="is an input"):
        ResultsFolder.open(alias, "00", inputs=[data / "sequences"])
    assert np.array_equal(sorted(p.name for p in tmp_path.iterdir()), ["alias", "data"])
