"""The command line never deletes or overwrites what it did not create, keeps finished work on
signals, and refuses bad values before the first frame."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from caelo_graph.errors import OutputError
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
def kitti_copy(kitti_tree, tmp_path: Path) -> Path:
    """A writable copy of the bundled sample's KITTI tree."""
    return kitti_tree(tmp_path / "kitti")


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


@pytest.mark.slow
@pytest.mark.parametrize("where", ["root", "sequences", "parent"])
def test_out_at_or_above_the_data_is_refused(kitti_copy: Path, where: str) -> None:
    out = {"root": kitti_copy, "sequences": kitti_copy / "sequences", "parent": kitti_copy.parent}[where]
    before = snapshot(kitti_copy)
    res = run_cli("odom", "--kitti-root", str(kitti_copy), "--seq", "00", *FAST, "--out", str(out))
    one_error_line(res, "is an input of this run or a folder above one")
    assert snapshot(kitti_copy) == before


@pytest.mark.slow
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


@pytest.mark.slow
def test_link_out_writes_into_its_target(tmp_path: Path) -> None:
    target = tmp_path / "target"
    target.mkdir()
    link = tmp_path / "link"
    link.symlink_to(target)
    res = run_cli("odom", *FAST, "--out", str(link))
    assert res.returncode == 0, res.stderr
    assert link.is_symlink() and (target / "poses.txt").is_file() and (target / MARKER).is_file()


# -- the normal run: marker, umask, weights, overwrite, latest --------------------------------------
@pytest.mark.slow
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

    assert metrics["weights"]["cae3d"]["sha256"] == hashlib.sha256((WEIGHTS_DIR / "cae3d_distilled.pt").read_bytes()).hexdigest()


@pytest.mark.slow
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


@pytest.mark.slow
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
@pytest.mark.slow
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
    one_error_line(res, "holds files caelo-graph did not write")  # no marker: not a training run of ours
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


# -- every writer: --json, --viz, markers, the data's folders --------------------------
MATCH = ["match", "--frames", "0:2", "--no-progress"]


@pytest.mark.slow
@pytest.mark.parametrize("target", ["poses/00.txt", "sequences/00/velodyne/000009.bin"])
@pytest.mark.parametrize("overwrite", [False, True])
def test_json_never_replaces_an_input(kitti_copy: Path, target: str, overwrite: bool) -> None:
    before = snapshot(kitti_copy)
    res = run_cli(*MATCH, "--kitti-root", str(kitti_copy), "--seq", "00", "--json", str(kitti_copy / target),
                  *(["--overwrite"] if overwrite else []))
    one_error_line(res, "inside the data of this run")
    assert snapshot(kitti_copy) == before


@pytest.mark.slow
def test_json_replaces_an_existing_file_only_with_overwrite(tmp_path: Path) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes")
    for command in (["compare", "--no-kiss", "--frames", "0:2", "--no-progress"], MATCH):
        res = run_cli(*command, "--json", str(notes))
        one_error_line(res, "exists; pass --overwrite to replace it")
        assert notes.read_text() == "my notes"
    res = run_cli(*MATCH, "--json", str(notes), "--overwrite")
    assert res.returncode == 0, res.stderr
    assert json.loads(notes.read_text())["pairs"] == 1


@pytest.mark.slow
def test_viz_file_is_new_or_replaced_only_with_overwrite(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    rrd = tmp_path / "important.rrd"
    rrd.write_bytes(b"a recording of mine")
    res = run_cli("odom", *FAST, "--out", str(tmp_path / "run"), "--viz", str(rrd))
    one_error_line(res, "exists; pass --overwrite to replace it")
    assert rrd.read_bytes() == b"a recording of mine" and not (tmp_path / "run").exists()
    # A refused --out writes no recording either.
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "thesis.tex").write_text("mine")
    res = run_cli("odom", *FAST, "--out", str(tmp_path / "busy"), "--viz", str(tmp_path / "new.rrd"))
    one_error_line(res, "holds files caelo-graph did not write")
    assert not (tmp_path / "new.rrd").exists()
    res = run_cli("odom", "--frames", "0:2", "--no-progress", "--map-voxel", "0", "--out", str(tmp_path / "run"),
                  "--viz", str(rrd), "--overwrite")
    assert res.returncode == 0, res.stderr
    assert rrd.read_bytes() != b"a recording of mine" and rrd.stat().st_size > 1000
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left


def test_viz_without_a_viewer_on_path_is_one_line(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    env = {**os.environ, "PATH": "/usr/bin:/bin"}
    res = subprocess.run([*CLI, "odom", *FAST, "--out", str(tmp_path / "run"), "--viz"], capture_output=True,
                         text=True, env=env, timeout=600)
    one_error_line(res, "--viz: no Rerun viewer on PATH")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("listed", ["thesis.tex", "../x", ".", "sub/poses.txt", ""])
def test_a_marker_lists_only_files_the_run_writes(tmp_path: Path, listed: str) -> None:
    from caelo_graph.runs.outputs import RUN_FILES

    out = tmp_path / "run"
    (out / "sub").mkdir(parents=True)
    for name in ("thesis.tex", "poses.txt", "sub/poses.txt"):
        (out / name).write_text("mine")
    (tmp_path / "x").write_text("mine too")
    (out / MARKER).write_text(json.dumps({"tool": "caelo-graph", "state": "complete",
                                          "files": ["poses.txt", listed]}))
    before = snapshot(tmp_path)
    with pytest.raises(OutputError, match="its marker lists"):
        ResultsFolder.open(out, "00", overwrite=True, writes=RUN_FILES)
    assert snapshot(tmp_path) == before


def test_a_hand_edited_marker_is_refused_by_the_command(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "thesis.tex").write_text("three years of work")
    (out / MARKER).write_text(json.dumps({"tool": "caelo-graph", "state": "complete", "files": ["thesis.tex"]}))
    res = run_cli("odom", *FAST, "--out", str(out), "--overwrite")
    one_error_line(res, "its marker lists 'thesis.tex'")
    assert (out / "thesis.tex").read_text() == "three years of work"


@pytest.mark.parametrize("option, target", [
    ("--out", "sequences/00/velodyne/res.bin"),
    ("--out", "sequences/00/velodyne/run1"),
    ("--out", "sequences/00/run1"),
    ("--out", "poses/run2"),
    ("--viz", "sequences/00/velodyne/x.rrd"),
])
@pytest.mark.slow
def test_no_output_inside_the_data(kitti_copy: Path, tmp_path: Path, option: str, target: str) -> None:
    if option == "--viz":
        pytest.importorskip("rerun")
    before = snapshot(kitti_copy)
    extra = ["--out", str(tmp_path / "run")] if option == "--viz" else []
    res = run_cli("odom", "--kitti-root", str(kitti_copy), "--seq", "00", *FAST, option, str(kitti_copy / target),
                  *extra)
    one_error_line(res, "inside the data of this run")
    assert snapshot(kitti_copy) == before and not (tmp_path / "run").exists()


def test_check_outside_data_is_the_rule_for_every_writer(tmp_path: Path) -> None:
    from caelo_graph.io.results import check_outside_data

    seq = tmp_path / "kitti" / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (tmp_path / "kitti" / "poses").mkdir()
    bag = tmp_path / "bags" / "drive.bag"
    bag.parent.mkdir()
    bag.write_bytes(b"")
    data = [seq, tmp_path / "kitti" / "poses" / "00.txt", bag]
    for bad in (seq / "velodyne" / "x", seq, tmp_path / "kitti" / "poses" / "r", bag.parent / "run", tmp_path):
        with pytest.raises(OutputError, match="inside the data of this run|is an input of this run"):
            check_outside_data(bad, data, option="--out")
    for good in (tmp_path / "runs" / "a", tmp_path / "kitti" / "results"):
        assert check_outside_data(good, data, option="--out") == good.resolve()


def _trial(out: str, barrier: object, k: int) -> str:
    """One of several processes opening ``out`` at once; the winner holds it a moment before it
    stages, as a real run does while it computes."""
    barrier.wait()  # type: ignore[attr-defined]
    try:
        folder = ResultsFolder.open(Path(out), "00")
    except OutputError:
        return "lost"
    try:
        time.sleep(0.01)
        (folder.staging() / f"run{k}.txt").write_text(f"{k}\n")
        folder.commit("complete")
    except Exception as err:  # noqa: BLE001 - reported to the test
        return f"broken {type(err).__name__}: {err}"
    return f"won{k}"


def test_concurrent_opens_of_one_new_folder_have_one_winner(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import multiprocessing as mp

    # Each process is held up for 0-4 ms before it locks, in a pattern that changes with the trial
    # and the process: the scheduler's worst cases, reached in every run of the test.
    lock = ResultsFolder._lock

    def held_up(self: ResultsFolder) -> None:
        time.sleep(0.001 * (hash(self.path.parent.name + str(os.getpid())) % 5))
        lock(self)

    monkeypatch.setattr(ResultsFolder, "_lock", held_up)
    ctx = mp.get_context("fork")
    trials, procs = 50, 4
    with ctx.Manager() as manager, ctx.Pool(procs) as pool:
        for t in range(trials):
            out = tmp_path / f"t{t}" / "run"
            barrier = manager.Barrier(procs)
            got = pool.starmap(_trial, [(str(out), barrier, k) for k in range(procs)])
            winners = [g for g in got if g.startswith("won")]
            assert len(winners) == 1 and len(winners) + got.count("lost") == procs, (t, got)
            k = int(winners[0][3:])
            names = sorted(p.name for p in out.iterdir())
            assert names == sorted([MARKER, LOCK, f"run{k}.txt"]), (t, names)
            assert json.loads((out / MARKER).read_text())["files"] == [f"run{k}.txt"]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["loop", "long name", "long json", "long viz", "json loop"])
def test_odd_places_are_one_line_errors(tmp_path: Path, kind: str) -> None:
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    long = tmp_path / ("n" * 300)
    option, target, words = {
        "loop": ("--out", str(loop / "run"), "symbolic link"),
        "long name": ("--out", str(long), "name too long"),
        "long json": ("--json", str(long) + ".json", "name too long"),
        "long viz": ("--viz", str(long) + ".rrd", "name too long"),
        "json loop": ("--json", str(loop / "x.json"), "symbolic link"),
    }[kind]
    if option == "--viz":
        pytest.importorskip("rerun")
    command = MATCH if option == "--json" else ["odom", *FAST]
    extra = ["--out", str(tmp_path / "run")] if option == "--viz" else []
    res = run_cli(*command, option, target, *extra)
    one_error_line(res, words)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loop"]


# -- a full disk: one line naming the place and the cause; the frames done kept where they fit -----
PAGE = 4096


@pytest.fixture()
def small_disk(tmp_path: Path):
    """Mount a small tmpfs (a real full disk) and yield a function ``(bytes, inodes) -> folder``;
    skipped where mounting is not permitted (not root, or no mount in this container)."""
    mounts: list[Path] = []

    def mount(size: int = 1 << 20, inodes: int | None = None) -> Path:
        where = tmp_path / f"disk{len(mounts)}"
        where.mkdir()
        opts = f"size={size}" + (f",nr_inodes={inodes}" if inodes else "")
        res = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(where)], capture_output=True)
        if res.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {res.stderr.decode().strip()}")
        mounts.append(where)
        return where

    yield mount
    for where in mounts:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def fill(disk: Path, leave: int) -> None:
    """Leave ``leave`` bytes free on ``disk`` (a ballast file beside the output)."""
    st = os.statvfs(disk)
    (disk / "ballast").write_bytes(b"\0" * (st.f_bavail * st.f_frsize - leave))


@pytest.mark.slow
def test_full_disk_at_trajectory_png_keeps_the_poses(small_disk) -> None:  # noqa: ANN001
    from caelo_graph.runs.outputs import RUN_FILES

    disk = small_disk()
    # The small outputs (poses.txt, metrics.json, ...) and the lock take a page each; three pages
    # more do not hold trajectory.png (~35 kB).
    small = RUN_FILES - {"trajectory.png", "map.ply", "loops.txt", "graph.g2o"}
    fill(disk, (len(small) + 1 + 3) * PAGE)
    out = disk / "run"
    res = run_cli("odom", "--frames", "0:2", "--no-progress", "--map-voxel", "0", "--out", str(out))
    one_error_line(res, "trajectory.png: cannot write (No space left on device)")
    assert "kept" in res.stderr
    assert len((out / "poses.txt").read_text().splitlines()) == 2
    marker = json.loads((out / MARKER).read_text())
    assert marker["state"] == "partial" and "poses.txt" in marker["files"] and "trajectory.png" not in marker["files"]
    assert [p.name for p in out.iterdir() if p.name.startswith(".caelo-graph-partial")] == []


@pytest.mark.slow
def test_full_disk_while_staging_is_one_line(small_disk) -> None:  # noqa: ANN001
    disk = small_disk(inodes=4)  # the mount's root, the folder, its lock: no inode for the staging folder
    out = disk / "run"
    res = run_cli("odom", "--frames", "0:2", "--no-progress", "--map-voxel", "0", "--out", str(out))
    one_error_line(res, "No space left on device")
    assert str(out) in res.stderr
