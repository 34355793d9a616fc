"""Training and batch runs under faults and attacks: a checkpoint whose pickle would run code, a
training folder holding the user's files or inside the data, a batch killed with kill -9 then
resumed, --resume with other settings or over an interrupted sequence, stops (serial and Ray),
a Ray worker's error, and what a local Ray listens on. KITTI trees from the bundled sample."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch

from caelo_graph.cli import main
from caelo_graph.io.results import MARKER, read_marker
from caelo_graph.runs import batch

CLI = [sys.executable, "-m", "caelo_graph.cli"]


@pytest.fixture(scope="module")
def small_tree(kitti_tree) -> Path:
    """00 and 02: the sample's first 2 scans."""
    return kitti_tree(frames=2, copies=("02",))


@pytest.fixture(scope="module")
def batch_tree(kitti_tree) -> Path:
    """00 and 02 with all 20 sample scans, 05 without calib.txt (fails to open)."""
    root = kitti_tree(copies=("02", "05"))
    (root / "sequences" / "05" / "calib.txt").unlink()
    return root


class _Payload:
    """Pickled as a call of os.system: what an attacker's checkpoint.pt does when unpickled."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


def _train(tree: Path, out: Path, *extra: str) -> int:
    return main(["train", "cae2d", "--kitti-root", str(tree), "--seqs", "00", "--epochs", "1",
                 "--batch-size", "2", "--out", str(out), "--no-progress", *extra])


@pytest.fixture(scope="module")
def trained(small_tree: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A training folder written by ``train cae2d`` (one step on 2 scans)."""
    out = tmp_path_factory.mktemp("train") / "run"
    assert _train(small_tree, out) == 0
    return out


@pytest.mark.slow
def test_a_checkpoint_whose_pickle_runs_code_is_refused_unread(trained: Path, small_tree: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
    ck = torch.load(trained / "checkpoint.pt", weights_only=True)  # ours: plain tensors and numbers
    assert ck["step"] == 1 and "optimizer" in ck
    folder = tmp_path / "planted"
    shutil.copytree(trained, folder)
    pwned = tmp_path / "pwned"
    torch.save({"identity": _Payload(f"touch {pwned}")}, folder / "checkpoint.pt")
    capsys.readouterr()
    assert _train(small_tree, folder, "--resume") == 2
    err = capsys.readouterr().err.strip()
    assert not pwned.exists()
    assert "refused" in err and "checkpoint.pt" in err and len(err.splitlines()) == 1
    # Planted in a folder caelo-graph did not mark: refused before anything is read.
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(folder / "checkpoint.pt", bare / "checkpoint.pt")
    assert _train(small_tree, bare, "--resume") == 2
    assert not pwned.exists() and sorted(p.name for p in bare.iterdir()) == ["checkpoint.pt"]


@pytest.mark.slow
def test_train_out_never_replaces_user_files_nor_writes_into_the_data(trained: Path, small_tree: Path,
                                                                      tmp_path: Path) -> None:
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "cae2d.pt").write_bytes(b"the user's own weights")
    for extra in ((), ("--overwrite",)):
        assert _train(small_tree, mine, *extra) == 2
    assert (mine / "cae2d.pt").read_bytes() == b"the user's own weights"
    assert sorted(p.name for p in mine.iterdir()) == ["cae2d.pt"]

    velodyne = small_tree / "sequences" / "00" / "velodyne"
    before = sorted(p.name for p in velodyne.iterdir())
    assert _train(small_tree, velodyne) == 2
    assert sorted(p.name for p in velodyne.iterdir()) == before

    # An earlier run's folder: refused without a flag; --overwrite replaces only what training wrote.
    again = tmp_path / "again"
    shutil.copytree(trained, again)
    (again / "notes.txt").write_text("mine")
    assert _train(small_tree, again) == 2
    old = (again / "cae2d.pt").read_bytes()
    assert _train(small_tree, again, "--overwrite", "--seed", "1") == 0
    assert (again / "notes.txt").read_text() == "mine" and (again / "cae2d.pt").read_bytes() != old
    marker = read_marker(again)
    assert marker["state"] == "complete" and "notes.txt" not in marker["files"]
    assert {"checkpoint.pt", "cae2d.pt"} <= set(marker["files"])


def _odom(tree: Path, out: Path, *extra: str, seqs: tuple[str, ...] = ("00", "02")) -> list[str]:
    return [*CLI, "odom", "--kitti-root", str(tree), "--seq", *seqs, "--no-progress", "--out", str(out), *extra]


@pytest.mark.slow
def test_a_batch_killed_outright_is_finished_by_resume(batch_tree: Path, tmp_path: Path) -> None:
    out = tmp_path / "batch"
    proc = subprocess.Popen(_odom(batch_tree, out, "--frames", "0:4"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        while proc.poll() is None and (read_marker(out / "00") or {}).get("state") != "complete":
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == -signal.SIGKILL, stderr
    assert not (out / "summary.json").exists()
    done_00 = (out / "00" / "poses.txt").read_text()
    res = subprocess.run(_odom(batch_tree, out, "--frames", "0:4", "--resume"), capture_output=True, text=True,
                         timeout=900)
    assert res.returncode == 0, res.stderr
    assert "skipped 1 complete sequence(s): 00" in res.stderr and "Traceback" not in res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(summary["sequences"]) == ["00", "02"] and summary["failed"] == []
    assert (out / "00" / "poses.txt").read_text() == done_00
    assert len((out / "02" / "poses.txt").read_text().splitlines()) == 4
    assert read_marker(out)["state"] == "complete"

    # --resume with other frames: nothing pooled from the first run, every sequence runs again.
    res = subprocess.run(_odom(batch_tree, out, "--frames", "0:3", "--resume"), capture_output=True, text=True,
                         timeout=900)
    assert res.returncode == 0, res.stderr
    assert "sequence 00 runs again: it ran with other settings (frames)" in res.stderr, res.stderr
    for s in ("00", "02"):
        assert len((out / s / "poses.txt").read_text().splitlines()) == 3
    assert json.loads((out / "summary.json").read_text())["pooled"]["frames"] == 6


@pytest.mark.slow
def test_resume_runs_an_interrupted_sequence_and_a_stop_reports_the_rest_not_run(batch_tree: Path,
                                                                                tmp_path: Path) -> None:
    tasks = [batch.SequenceTask(s, str(tmp_path / s), str(batch_tree), "0:6", overwrite=True)
             for s in ("00", "05", "02")]
    seen: list[int] = []
    results = batch.run_batch(tasks, on_frame=lambda s, i, info: seen.append(i), should_stop=lambda: len(seen) >= 2)
    assert [r.seq for r in results] == ["00", "05", "02"]
    assert results[0].error == f"interrupted: the 2 frames done are written to {tasks[0].out}"
    assert [r.error for r in results[1:]] == [batch.NOT_RUN] * 2
    assert len((tmp_path / "00" / "poses.txt").read_text().splitlines()) == 2
    assert read_marker(tmp_path / "00")["state"] == "interrupted"
    assert not batch.is_complete(tmp_path / "00")
    to_run, skipped = batch.resume_plan(tasks, resume=True)
    assert [t.seq for t in to_run] == ["00", "05", "02"] and skipped == []
    # Run to the end, the same task is complete for its own settings only.
    assert batch.run_batch(tasks[:1])[0].ok
    assert batch.is_complete(tmp_path / "00", batch.task_identity(tasks[0]))
    other = batch.SequenceTask("00", tasks[0].out, str(batch_tree), "0:6", sets=("backend.kind=none",))
    state, why = batch.resume_state(tmp_path / "00", batch.task_identity(other))
    assert state == "other" and "config.backend.kind" in why


# ---------------------------------------------------------------- Ray (slow: a local Ray each)

@pytest.fixture(scope="module")
def loopback_ray():
    pytest.importorskip("ray")
    from caelo_graph.runs.ray_session import ray_session

    with ray_session("local") as r:
        yield r


@pytest.mark.slow
def test_ray_map_names_worker_errors_and_reports_stopped_tasks_not_run(loopback_ray, batch_tree: Path,
                                                                       tmp_path: Path) -> None:
    from caelo_graph.runs.ray_session import ray_map

    def _raises_on_two(n: int) -> int:  # nested: Ray pickles it by value
        if n == 2:
            raise ValueError("a bug in the worker")
        return 10 * n

    fail = lambda item, err: ("failed", item, err)  # noqa: E731
    got = ray_map(_raises_on_two, [1, 2, 3], "local", fail, cpus_per_task=1)
    assert got == [10, ("failed", 2, "ValueError: a bug in the worker"), 30]
    def _slow(n: int) -> int:
        time.sleep(60)
        return n

    stopped = ray_map(_slow, [1, 3], "local", fail, cpus_per_task=1, should_stop=lambda: True)
    assert stopped == [("failed", 1, batch.NOT_RUN), ("failed", 3, batch.NOT_RUN)]

    # A stop under Ray: the running sequence writes its frames done, the others are not run.
    tasks = [batch.SequenceTask(s, str(tmp_path / s), str(batch_tree), None, overwrite=True) for s in ("00", "02")]
    seen: list[int] = []
    results = batch.run_batch(tasks, "local", on_frame=lambda s, i, info: seen.append(i),
                              should_stop=lambda: len(seen) >= 2)
    n = len((tmp_path / "00" / "poses.txt").read_text().splitlines())
    assert 2 <= n < 20 and results[0].error == f"interrupted: the {n} frames done are written to {tasks[0].out}"
    assert read_marker(tmp_path / "00")["state"] == "interrupted"
    assert results[1].error == batch.NOT_RUN and not (tmp_path / "02").exists()


def _listening(pids: set[int]) -> list[str]:
    """The local addresses on which the processes ``pids`` listen (TCP and UDP)."""
    out = subprocess.run(["ss", "-ltunpH"], capture_output=True, text=True, check=True).stdout
    return [line.split()[4] for line in out.splitlines() if any(f"pid={p}," in line for p in pids)]


def _is_loopback(address: str) -> bool:
    host = address.rsplit(":", 1)[0].strip("[]")
    return host.startswith("127.") or host in ("::1", "::ffff:127.0.0.1") or host.startswith("::ffff:127.")


@pytest.mark.slow
def test_a_local_ray_listens_on_loopback_only_and_is_gone_after_the_run(batch_tree: Path, tmp_path: Path) -> None:
    psutil = pytest.importorskip("psutil")
    pytest.importorskip("ray")
    ray_tmp = tempfile.mkdtemp(prefix="cgray", dir="/tmp")  # short: Ray's socket paths are bounded
    env = {**os.environ, "RAY_TMPDIR": ray_tmp}
    env.pop("RAY_ADDRESS", None)
    try:
        for address in ("bogus",):  # not an address ('auto' finds any Ray running on the machine)
            res = subprocess.run(_odom(batch_tree, tmp_path / address, "--ray", address, seqs=("00",)),
                                 capture_output=True, text=True, timeout=300, env=env)
            errors = [ln for ln in res.stderr.splitlines() if "error" in ln]
            assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
            assert len(errors) == 1 and "--ray bogus: cannot start or reach Ray" in errors[0], res.stderr
            assert not (tmp_path / address).exists()

        proc = subprocess.Popen(_odom(batch_tree, tmp_path / "ray", "--ray", "--frames", "0:3"), env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        seen: set[int] = set()
        addresses: set[str] = set()
        while proc.poll() is None:
            try:
                kids = {c.pid for c in psutil.Process(proc.pid).children(recursive=True)}
            except psutil.NoSuchProcess:
                break
            seen |= kids | {proc.pid}
            addresses |= set(_listening(seen))
            time.sleep(0.2)
        _, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 0, stderr
        assert len(addresses) >= 4, addresses  # the GCS, the raylet's two, the driver, the workers
        assert [a for a in addresses if not _is_loopback(a)] == []
        deadline = time.monotonic() + 30  # the agents notice the raylet's end on their next poll
        while time.monotonic() < deadline and any(psutil.pid_exists(p) for p in seen - {proc.pid}):
            time.sleep(0.5)
        left = [p for p in seen - {proc.pid} if psutil.pid_exists(p)]
        assert left == [], [psutil.Process(p).cmdline() for p in left if psutil.pid_exists(p)]
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
