"""Scaling out with Ray: ``match --seqs --ray`` gives the serial figures and survives a
broken sequence; ``train --ray`` (Ray Data extraction, Ray Train DDP) learns with 2 workers, resumes
from its checkpoint, and with 1 worker gives the single-process weights bit for bit.

A local Ray with 2 CPUs, started once for the module; KITTI trees built from the bundled sample.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

ray = pytest.importorskip("ray")  # the dev extra installs it; the runtime does not need it
pytest.importorskip("ray.train.torch")
pytest.importorskip("ray.data")

from caelo_graph.train import local as training  # noqa: E402
from caelo_graph.cli import main  # noqa: E402
from caelo_graph.config import load_config, train_config  # noqa: E402
from caelo_graph.io.datasets import open_sequence  # noqa: E402
from caelo_graph.io.kitti import SAMPLE_ROOT  # noqa: E402
from caelo_graph.models.loading import load_cae2d, weights_meta  # noqa: E402
from caelo_graph.runs.pairs import pool_summaries  # noqa: E402

SCANS = 6  # per sequence of the tree
# Ray Data copies its context with deprecated fields; not ours to fix.
pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::DeprecationWarning:ray.data")]


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray with 2 CPUs (an already running one is used and left running)."""
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A KITTI tree from the sample's first 6 scans: 00, 02 (a copy) and 05 (a copy without
    calib.txt: it fails to open with a one-line DatasetError)."""
    root = tmp_path_factory.mktemp("ray") / "kitti"
    shutil.copytree(SAMPLE_ROOT, root)
    seqs = root / "sequences"
    for f in sorted((seqs / "00" / "velodyne").iterdir())[SCANS:]:
        f.unlink()
    poses = root / "poses" / "00.txt"
    poses.write_text("".join(poses.read_text().splitlines(True)[:SCANS]))
    times = seqs / "00" / "times.txt"
    if times.is_file():
        times.write_text("".join(times.read_text().splitlines(True)[:SCANS]))
    for s in ("02", "05"):
        shutil.copytree(seqs / "00", seqs / s)
    shutil.copy(poses, root / "poses" / "02.txt")
    (seqs / "05" / "calib.txt").unlink()
    return root


def _without_timings(d):
    """The figures without wall times and the command line (the rest is deterministic)."""
    if isinstance(d, dict):
        return {k: _without_timings(v) for k, v in d.items() if k not in ("ransac_ms_mean", "command")}
    if isinstance(d, list):
        return [_without_timings(v) for v in d]
    return d


@pytest.fixture(scope="module")
def match_runs(tree: Path, local_ray, tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[int, dict]]:
    """``match --seqs 00 05 02`` one after another and on Ray: (exit code, JSON) each."""
    out = tmp_path_factory.mktemp("match")
    runs = {}
    for mode, extra in (("serial", []), ("ray", ["--ray"])):
        path = out / f"{mode}.json"
        rc = main(["match", "--kitti-root", str(tree), "--seqs", "00", "05", "02", "--frames", "0:3",
                   "--max-gap", "2", "--no-progress", "--json", str(path), *extra])
        runs[mode] = (rc, json.loads(path.read_text()))
    return runs


@pytest.mark.slow
def test_match_over_ray_equals_serial(match_runs: dict[str, tuple[int, dict]]) -> None:
    (_, serial), (_, on_ray) = match_runs["serial"], match_runs["ray"]
    assert list(on_ray["sequences"]) == list(serial["sequences"]) == ["00", "02"]
    assert _without_timings(on_ray) == _without_timings(serial)
    seqs = on_ray["sequences"]
    assert on_ray["pooled"]["clean"] == pool_summaries([seqs["00"], seqs["02"]], 2)
    assert on_ray["pooled"]["clean"]["pairs"] == 2 * 3  # 2 gap-1 and 1 gap-2 pair each


def test_a_broken_sequence_in_a_match_batch_is_reported_and_the_others_complete(
    match_runs: dict[str, tuple[int, dict]], capsys: pytest.CaptureFixture
) -> None:
    for rc, d in match_runs.values():
        assert rc == 1
        assert [f["sequence"] for f in d["failed"]] == ["05"]
        assert "calib.txt not found" in d["failed"][0]["error"] and "\n" not in d["failed"][0]["error"]
        assert sorted(d["sequences"]) == ["00", "02"] and d["sequences"]["02"]["pairs"] == 3


@pytest.mark.slow
def test_ray_data_patches_are_the_single_process_patches(tree: Path, local_ray) -> None:
    import ray.data

    from caelo_graph.train.ray import _columns, patches_dataset, scan_items

    cfg = load_config()
    seq = open_sequence("00", cfg, tree, slice(0, 2))
    cae2d = load_cae2d()
    want = training.training_patches([seq[0], seq[1]], cae2d, patches_per_scan=8, seed=4)
    ds, _ = patches_dataset(ray.data, scan_items([seq]), cae2d, 8, 4, cfg.detection, cfg.description,
                            cfg.projection)
    got = _columns(ds.iter_batches(batch_size=None, batch_format="numpy"))
    assert list(got["index"]) == list(range(len(want)))
    assert np.array_equal(np.concatenate([np.asarray(c, np.int64) for c in got["cells"]]), want.flat)
    assert np.array_equal(got["scale"], want.scale)


@pytest.mark.slow
def test_two_workers_learn_and_a_resumed_run_continues(tree: Path, local_ray, tmp_path: Path) -> None:
    out = tmp_path / "cae2d"
    args = ["train", "cae2d", "--kitti-root", str(tree), "--seqs", "00", "02", "--ray", "--workers", "2",
            "--batch-size", "2", "--lr", "3e-3", "--out", str(out), "--no-progress"]
    assert main([*args, "--epochs", "2"]) == 0
    first = torch.load(out / "checkpoint.pt", weights_only=True)
    # 12 scans, 6 a worker, 2 a step: 3 steps an epoch; the loss is the mean over both workers.
    assert first["epoch"] == 2 and first["step"] == 6 and first["identity"]["workers"] == 2
    assert first["epoch_losses"][1] < first["epoch_losses"][0]
    meta = weights_meta(out / "cae2d.pt")
    assert meta["ray"]["workers"] == 2 and meta["samples"] == 2 * SCANS and meta["epochs"] == 2
    load_cae2d(out / "cae2d.pt")  # the single-process weights format
    assert (out / "loss_cae2d.png").is_file()

    assert main([*args, "--epochs", "3"]) == 2  # a checkpoint is there: --resume or another folder
    assert main([*args, "--epochs", "3", "--resume"]) == 0
    more = torch.load(out / "checkpoint.pt", weights_only=True)
    assert more["epoch"] == 3 and more["step"] == 9
    assert more["step_losses"][:6] == first["step_losses"] and more["epoch_losses"][:2] == first["epoch_losses"]
    assert more["epoch_losses"][2] < first["epoch_losses"][0]
    assert weights_meta(out / "cae2d.pt")["epochs"] == 3


@pytest.mark.slow
def test_one_worker_gives_the_single_process_result(tree: Path, local_ray, tmp_path: Path) -> None:
    """Bit for bit: the same crops in the same order, and DDP over one process all-reduces each
    gradient with itself (and divides it by 1). Both with 1 torch thread."""
    from caelo_graph.train.ray import RayWorkers, train_on_ray

    seq = open_sequence("00", load_config(), tree, slice(0, 4))
    cfg = train_config("cae2d", epochs=2, batch_size=2, lr=3e-3, seed=3)
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        single = training.train_cae2d([seq[i] for i in range(len(seq))], tmp_path / "single", cfg)
    finally:
        torch.set_num_threads(prev)
    on_ray = train_on_ray("cae2d", [seq], tmp_path / "ray", cfg, RayWorkers(workers=1, cpus_per_worker=1, progress=False))
    assert on_ray.steps == single.steps == 4
    assert on_ray.step_losses == single.step_losses
    a, b = load_cae2d(single.weights).state_dict(), load_cae2d(on_ray.weights).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # The one-worker checkpoint is a single-process one: a single process resumes it.
    more = training.train_cae2d([seq[i] for i in range(len(seq))], tmp_path / "ray",
                                cfg.with_options("cae2d", epochs=3), resume=True)
    assert more.steps == 6 and more.step_losses[:4] == single.step_losses
