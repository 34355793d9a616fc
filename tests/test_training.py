"""Unsupervised CAE training: loss goes down, resume continues exactly, runs are deterministic,
an empty training set is a one-line error, the ``train`` config section reaches the loop (file,
``--set``, then the flags). Real KITTI scans from the bundled sample (conftest)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from caelo_graph.config import TrainConfig, load_config, train_config
from caelo_graph.train import local as T
from caelo_graph.errors import ConfigError, DatasetError
from caelo_graph.models.cae2d import CAE2D
from caelo_graph.models.loading import load_cae2d, load_cae3d, weights_meta

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def scans(sample_scans):
    """Three real scans: the bundled sample's first frames (KITTI 00 frames 16-18)."""
    return sample_scans[:3]


@pytest.fixture(scope="module")
def small_crops(scans):
    """Real ring crops cut to (3, 64, 128) windows: 6 samples, cheap to train on."""
    crops, masks = T.ring_crops(scans)
    c = np.concatenate([crops[:, :, :, 0:128], crops[:, :, :, 896:1024]])
    m = np.concatenate([masks[:, :, 0:128], masks[:, :, 896:1024]])
    return c, m


class Recorder:
    def __init__(self, stop_at: int | None = None) -> None:
        self.steps: list[tuple[int, int, float]] = []
        self.epochs: list[tuple[int, float]] = []
        self.stop_at = stop_at

    def on_step(self, step: int, total: int, loss: float) -> None:
        self.steps.append((step, total, loss))
        if self.stop_at is not None and step == self.stop_at:
            raise KeyboardInterrupt  # a run killed mid-epoch

    def on_epoch(self, epoch: int, loss: float) -> None:
        self.epochs.append((epoch, loss))


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def fit2d(crops, masks, out: Path, cfg: TrainConfig, **run):
    """The 2D CAE's task on precomputed crops through the training loop (``run``: resume, hooks)."""
    return T.fit(T.cae2d_task(crops, masks, cfg), out, cfg, **run)


def fit3d(patches, out: Path, cfg: TrainConfig):
    """The 3D CAE's task on precomputed patches through the training loop."""
    return T.fit(T.cae3d_task(patches, cfg), out, cfg)


# ---------------------------------------------------------------- 2D CAE


def test_train_cae2d_on_real_scans_writes_everything(scans, tmp_path):
    hooks = Recorder()
    res = T.train_cae2d(scans[:2], tmp_path, train_config("cae2d", epochs=1, batch_size=2, max_steps=1), hooks=hooks,
                        data="kitti 00 frames 16-17", command="caelo-graph train cae2d")
    assert res.steps == 1 and res.samples == 2 and hooks.steps[0][:2] == (1, 1)
    assert res.weights.is_file() and res.checkpoint.is_file() and res.curve and res.curve.is_file()
    assert res.curve.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = weights_meta(res.weights)
    assert meta["data"] == "kitti 00 frames 16-17" and meta["command"] == "caelo-graph train cae2d"
    assert meta["final_loss"] == pytest.approx(res.step_losses[0]) and "epochs" in meta
    assert np.isfinite(res.final_loss) and res.seconds_per_step > 0
    load_cae2d(res.weights)  # loads as the Table 1 network


def test_cae2d_loss_goes_down(small_crops, tmp_path):
    crops, masks = small_crops
    hooks = Recorder()
    res = fit2d(crops, masks, tmp_path, train_config("cae2d", epochs=8, batch_size=3, lr=3e-3), hooks=hooks)
    assert res.steps == 16 and res.epochs == 8 and len(hooks.epochs) == 8
    assert [s for s, _, _ in hooks.steps] == list(range(1, 17)) and hooks.steps[0][1] == 16
    assert res.epoch_losses[-1] < 0.5 * res.epoch_losses[0]


def test_masked_mse_ignores_empty_pixels():
    x = torch.randn(2, 3, 4, 8)
    mask = torch.rand(2, 4, 8) > 0.5
    recon = x.clone()
    recon[~mask.unsqueeze(1).expand_as(x)] += 100.0  # wrong only where empty
    assert T.masked_mse(recon, x, mask).item() == 0.0
    assert T.masked_mse(recon, x, None).item() > 1.0
    recon2 = x + 1.0
    assert T.masked_mse(recon2, x, mask).item() == pytest.approx(1.0)


def test_resume_after_a_kill_mid_epoch_equals_an_uninterrupted_run(small_crops, tmp_path):
    crops, masks = small_crops[0][:4], small_crops[1][:4]
    cfg = train_config("cae2d", epochs=3, batch_size=1, checkpoint_every=2)  # 4 steps per epoch, 12 in all
    full = fit2d(crops, masks, tmp_path / "full", cfg)

    with pytest.raises(KeyboardInterrupt):  # killed at step 7, after the checkpoint of step 6
        fit2d(crops, masks, tmp_path / "part", cfg, hooks=Recorder(stop_at=7))
    ck = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=True)
    assert ck["step"] == 6 and ck["epoch"] == 1 and ck["step_in_epoch"] == 2 and len(ck["step_losses"]) == 6

    hooks = Recorder()
    resumed = fit2d(crops, masks, tmp_path / "part", cfg, resume=True, hooks=hooks)
    assert [s for s, _, _ in hooks.steps] == list(range(7, 13))  # continues the step count
    assert resumed.steps == 12 and len(resumed.step_losses) == 12
    assert resumed.step_losses == full.step_losses  # loss history carried over, identical
    assert resumed.epoch_losses == full.epoch_losses
    assert _same_weights(load_cae2d(resumed.weights), load_cae2d(full.weights))

    # resume from an epoch-end checkpoint with more epochs extends the run
    more = fit2d(crops, masks, tmp_path / "part", cfg.with_options("cae2d", epochs=4), resume=True)
    assert more.steps == 16 and more.step_losses[:12] == full.step_losses


def test_cosine_schedule_falls_to_zero_and_resumes_exactly(small_crops, tmp_path):
    """train.lr_schedule=cosine: Adam's rate is lr at the first step and half a cosine down to ~0 at
    the last; a run killed mid-way and resumed equals the uninterrupted one, and a checkpoint of a
    constant-rate run is refused."""
    crops, masks = small_crops[0][:4], small_crops[1][:4]
    cfg = train_config("cae2d", epochs=2, batch_size=1, checkpoint_every=2, lr_schedule="cosine")  # 8 steps
    rates: list[float] = []
    real_step = torch.optim.Adam.step

    def spy(self, *a, **k):  # noqa: ANN001, ANN202
        rates.append(self.param_groups[0]["lr"])
        return real_step(self, *a, **k)

    torch.optim.Adam.step = spy
    try:
        full = fit2d(crops, masks, tmp_path / "full", cfg)
    finally:
        torch.optim.Adam.step = real_step
    assert rates[0] == pytest.approx(cfg.lr) and rates[4] == pytest.approx(cfg.lr / 2)
    assert rates[-1] == pytest.approx(0.5 * cfg.lr * (1 + math.cos(math.pi * 7 / 8)))
    assert full.meta["lr_schedule"] == "cosine"
    with pytest.raises(KeyboardInterrupt):
        fit2d(crops, masks, tmp_path / "part", cfg, hooks=Recorder(stop_at=5))
    resumed = fit2d(crops, masks, tmp_path / "part", cfg, resume=True)
    assert resumed.step_losses == full.step_losses
    assert _same_weights(load_cae2d(resumed.weights), load_cae2d(full.weights))
    with pytest.raises(ConfigError, match="different run"):
        fit2d(crops, masks, tmp_path / "part", cfg.with_options("cae2d", lr_schedule="constant"), resume=True)


def test_same_seed_same_weights_other_seed_differs(small_crops, tmp_path):
    crops, masks = small_crops
    runs = [fit2d(crops, masks, tmp_path / str(i),
                   train_config("cae2d", epochs=1, batch_size=2, max_steps=3, seed=s))
            for i, s in enumerate((5, 5, 6))]
    a, b, c = (load_cae2d(r.weights) for r in runs)
    assert _same_weights(a, b) and runs[0].step_losses == runs[1].step_losses
    assert not _same_weights(a, c)


def test_empty_training_set_is_a_one_line_error(tmp_path):
    for call in (
        lambda: T.train_cae2d([], tmp_path),
        lambda: T.train_cae3d([], CAE2D(), tmp_path),
        lambda: T.cae2d_task(np.zeros((0, 3, 64, 128), np.float32), None),
        lambda: T.cae3d_task(T.PatchSet(np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64))),
    ):
        with pytest.raises(DatasetError) as err:
            call()
        assert "empty" in str(err.value) and "\n" not in str(err.value)


# ---------------------------------------------------------------- 3D CAE


@pytest.fixture(scope="module")
def patch_set(scans):
    torch.manual_seed(0)
    return T.training_patches(scans[:2], CAE2D(), patches_per_scan=48, seed=0)


def test_training_patches_are_detected_multiscale_and_sparse(scans, patch_set):
    from caelo_graph.frontend.description import voxel_patches

    k = len(patch_set) // 3
    assert len(patch_set) == 3 * k and k > 0
    np.testing.assert_array_equal(np.bincount(patch_set.scale, minlength=3), [k, k, k])
    assert 0 < patch_set.occupied_fraction < 0.2
    dense = patch_set.dense(np.arange(len(patch_set)))
    assert dense.shape == (len(patch_set), 1, 16, 16, 16) and dense.dtype == np.float32
    # the keypoint is a scan point: its own voxel (centred slot 8,8,8) is occupied at every scale
    assert (dense[:, 0, 8, 8, 8] == 1).all()
    # PatchSet holds exactly description.voxel_patches' patches
    sp = voxel_patches(np.zeros((1, 3)) + 1e3, np.zeros((1, 3)) + 1e3, 0.16)
    both = T.PatchSet.from_sparse([sp, sp], [0, 1])
    np.testing.assert_array_equal(both.dense(np.array([1, 0]))[:, 0], np.concatenate([sp.to_dense(np.float32)] * 2))


@pytest.mark.slow
def test_train_cae3d_end_to_end_and_loss_goes_down(scans, patch_set, tmp_path):
    torch.manual_seed(0)
    res = T.train_cae3d(scans[:1], CAE2D(), tmp_path / "e2e",
                        train_config("cae3d", epochs=1, batch_size=16, max_steps=1, patches_per_scan=8))
    assert res.samples == 24 and res.weights.is_file() and res.curve and res.curve.is_file()
    assert load_cae3d(res.weights).encoder.activation == "relu"
    meta = weights_meta(res.weights)
    assert meta["pos_weight"] > 1 and meta["patches_per_scan"] == 8

    fit = fit3d(patch_set, tmp_path / "fit", train_config("cae3d", epochs=3, batch_size=32, max_steps=20))
    first, last = np.mean(fit.step_losses[:2]), np.mean(fit.step_losses[-4:])
    assert last < 0.8 * first
    # "auto" is sqrt(empty / occupied) over the training cells, counted here on the dense patches
    dense = patch_set.dense(np.arange(len(patch_set)))
    assert fit.meta["pos_weight"] == pytest.approx(math.sqrt((dense == 0).sum() / (dense == 1).sum()), rel=1e-12)


def test_auto_pos_weight_known_answer(tmp_path):
    """Two patches with 4 and 12 occupied cells: 16 occupied of 2 * 16^3, so sqrt(8176 / 16)."""
    flat = np.concatenate([[0, 1, 2, 4095], np.arange(100, 112)]).astype(np.int64)
    ps = T.PatchSet(flat, np.array([0, 4, 16], np.int64), np.array([0, 1], np.int64))
    assert ps.dense(np.arange(2)).sum() == 16
    want = math.sqrt((2 * 4096 - 16) / 16)
    assert T.auto_pos_weight(ps) == pytest.approx(want, rel=1e-12)
    one_step = train_config("cae3d", epochs=1, batch_size=2, max_steps=1)
    fit = fit3d(ps, tmp_path / "auto", one_step)
    assert fit.meta["pos_weight"] == pytest.approx(want, rel=1e-12)
    fixed = fit3d(ps, tmp_path / "fixed", one_step.with_options("cae3d", pos_weight=2.0))
    assert fixed.meta["pos_weight"] == 2.0


# ---------------------------------------------------------------- the train section


def test_max_steps_zero_runs_every_epoch_and_a_cap_stops_mid_epoch(small_crops, tmp_path):
    crops, masks = small_crops  # 6 crops, 2 a step: 3 steps an epoch
    every = fit2d(crops, masks, tmp_path / "all", train_config("cae2d", epochs=2, batch_size=2, max_steps=0))
    capped = fit2d(crops, masks, tmp_path / "cap", train_config("cae2d", epochs=2, batch_size=2, max_steps=4))
    assert (every.steps, every.epochs) == (6, 2) and (capped.steps, capped.epochs) == (4, 1)
    assert capped.step_losses == every.step_losses[:4]


def test_bad_training_options_are_refused_in_one_line():
    for items, words in (
        (["train.epochs=0"], "train.epochs: 0 must be >= 1"),
        (["train.seed=-1"], "train.seed: -1 must be >= 0"),
        (["train.cae2d.batch_size=0"], "train.cae2d.batch_size: 0 must be >= 1"),
        (["train.cae3d.pos_weight=heavy"], "train.cae3d.pos_weight: 'heavy' must be auto, a positive number"),
        (["train.cae3d.pos_weight=0"], "train.cae3d.pos_weight: 0 must be auto"),
        (["train.batch_size=8"], "unknown config key 'train.batch_size'"),
    ):
        with pytest.raises(ConfigError) as err:
            load_config(None, items)
        assert words in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="unknown training option"):
        train_config("cae2d", patches_per_scan=8)  # a cae3d option
    assert load_config(None, ["train.cae3d.pos_weight=null"]).train.cae3d.pos_weight is None
    assert load_config(None, ["train.cae3d.pos_weight=2"]).train.cae3d.pos_weight == 2.0


def _train_args(*argv: str):
    from caelo_graph.cli import build_parser
    from caelo_graph.commands.common import config_from_args
    from caelo_graph.commands.train import train_sets

    args = build_parser().parse_args(["train", *argv])
    return config_from_args(args, train_sets(args)).train


def test_train_options_come_from_the_file_then_set_then_the_flags(tmp_path):
    cfg = tmp_path / "train.yaml"
    cfg.write_text("train:\n  epochs: 5\n  lr: 0.002\n  seed: 4\n  cae2d:\n    batch_size: 3\n")
    assert _train_args("cae2d") == TrainConfig()
    from_file = _train_args("cae2d", "--config", str(cfg))  # no flag given: nothing overrides the file
    assert (from_file.epochs, from_file.lr, from_file.seed, from_file.cae2d.batch_size) == (5, 0.002, 4, 3)
    got = _train_args("cae2d", "--config", str(cfg), "--set", "train.epochs=3", "--set", "train.lr=0.5",
                      "--lr", "0.003", "--batch-size", "7")
    assert (got.epochs, got.lr, got.seed, got.cae2d.batch_size, got.cae3d.batch_size) == (3, 0.003, 4, 7, 256)
    assert _train_args("cae3d", "--batch-size", "64", "--device", "auto").cae3d.batch_size == 64


def test_cli_train_runs_with_the_configured_options(tmp_path: Path):
    from caelo_graph.cli import main

    cfg = tmp_path / "train.yaml"
    cfg.write_text("train:\n  epochs: 1\n  seed: 4\n  lr: 0.002\n  cae2d:\n    batch_size: 1\n    masked: false\n")
    out = tmp_path / "run"
    assert main(["train", "cae2d", "--seqs", "00", "--config", str(cfg), "--set", "train.max_steps=2",
                 "--out", str(out), "--no-progress"]) == 0
    meta = weights_meta(out / "cae2d.pt")
    assert (meta["steps"], meta["batch_size"], meta["lr"], meta["seed"]) == (2, 1, 0.002, 4)
    assert meta["loss"] == "MSE (all pixels)" and meta["samples"] == 20


def test_patch_set_from_rows_is_the_patch_set(patch_set):
    """A Ray worker rebuilds its PatchSet from one row of cells per patch: the same patches."""
    rows = [patch_set.flat[patch_set.offsets[k]:patch_set.offsets[k + 1]].astype(np.int16)
            for k in range(len(patch_set))]
    again = T.PatchSet.from_rows(rows, patch_set.scale)
    assert np.array_equal(again.flat, patch_set.flat) and np.array_equal(again.offsets, patch_set.offsets)
    assert np.array_equal(again.scale, patch_set.scale) and again.flat.dtype == np.int64
    assert len(T.PatchSet.from_rows([], np.zeros(0, np.int64))) == 0


# ---------------------------------------------------------------- train PATH: any input


@pytest.fixture(scope="module")
def npy_folder(scans, tmp_path_factory):
    """A folder of scans as a user records them: the sample's first three scans as .npy (N, 3) float32."""
    d = tmp_path_factory.mktemp("npy_scans")
    for i, s in enumerate(scans):
        np.save(d / f"{i:06d}.npy", s.points.astype(np.float32))
    return d


def _train_cli(*argv: str) -> int:
    from caelo_graph.cli import main

    return main(["train", *argv, "--epochs", "1", "--set", "train.max_steps=1", "--no-progress"])


def _marker(folder: Path) -> dict:
    import json

    from caelo_graph.io.results import MARKER

    return json.loads((folder / MARKER).read_text())


def test_cli_train_cae2d_on_the_sample_as_a_path_keeps_the_kitti_ring(sample_root, tmp_path):
    """A KITTI root as PATH trains on its sequences as --kitti-root does (it once read only one);
    a sequence folder as PATH on that sequence."""
    out = tmp_path / "run"
    assert _train_cli("cae2d", str(sample_root), "--frames", "0:2", "--batch-size", "1", "--out", str(out)) == 0
    meta = weights_meta(out / "cae2d.pt")
    assert meta["samples"] == 2 and meta["steps"] == 1 and "sequences 00 (2 scans)" in meta["data"]
    ring = meta["ring"]
    assert ring["sensor"] == "HDL-64E" and "inferred" not in ring  # a KITTI tree keeps the HDL-64E ring
    assert (ring["projection"]["beams"], ring["projection"]["crop_rows"]) == (64, 64)
    assert _marker(out)["ring"] == ring and _marker(out)["state"] == "complete"
    load_cae2d(out / "cae2d.pt")
    one = tmp_path / "one"
    assert _train_cli("cae2d", str(sample_root / "sequences" / "00"), "--frames", "0:2", "--batch-size", "1",
                      "--out", str(one)) == 0
    assert "(kitti, 2 scans)" in weights_meta(one / "cae2d.pt")["data"]


def test_cli_train_on_a_folder_of_scans_infers_the_ring_and_writes_it(npy_folder, tmp_path):
    out2, out3 = tmp_path / "cae2d", tmp_path / "cae3d"
    assert _train_cli("cae2d", str(npy_folder), "--batch-size", "2", "--out", str(out2)) == 0
    meta = weights_meta(out2 / "cae2d.pt")
    assert meta["samples"] == 3 and f"{npy_folder} (folder, 3 scans)" == meta["data"]
    ring = meta["ring"]
    assert ring["sensor"] == "auto" and ring["inferred"]["beams"] == 64 and ring["inferred"]["scans"] >= 1
    assert ring["projection"]["beams"] == 64
    # the 3D CAE on the same folder, with the 2D CAE just trained there
    assert _train_cli("cae3d", str(npy_folder), "--cae2d", str(out2 / "cae2d.pt"), "--batch-size", "8",
                      "--set", "train.cae3d.patches_per_scan=4", "--out", str(out3)) == 0
    meta3 = weights_meta(out3 / "cae3d.pt")
    assert meta3["ring"] == ring and meta3["patches_per_scan"] == 4 and meta3["samples"] > 0
    load_cae3d(out3 / "cae3d.pt")


def test_cli_train_with_a_sensor_preset_trains_on_its_ring(sample_root, tmp_path):
    out = tmp_path / "run"
    assert _train_cli("cae2d", str(sample_root), "--sensor", "VLP-16", "--frames", "0:1", "--batch-size", "1",
                      "--out", str(out)) == 0
    ring = weights_meta(out / "cae2d.pt")["ring"]
    assert ring["sensor"] == "VLP-16" and (ring["projection"]["beams"], ring["projection"]["crop_rows"]) == (16, 16)


def test_cli_train_on_a_kitti_root_with_sensor_auto_infers_the_ring(kitti_tree, tmp_path):
    """A KITTI root with ``--sensor auto`` infers the ring from the first sequence (it once trained on
    the HDL-64E ring whatever the scans): the sample's scans cut to every 4th laser train on 16 rows."""
    from caelo_graph.io.kitti import SAMPLE_ROOT, read_velodyne
    from caelo_graph.io.ring_geometry import kitti_laser_ids

    scans = []
    for f in sorted((SAMPLE_ROOT / "sequences" / "00" / "velodyne").iterdir())[:2]:
        xyzr = read_velodyne(f)
        scans.append(xyzr[kitti_laser_ids(xyzr[:, :3]) % 4 == 0])
    root, out = kitti_tree(scans=scans, copies=("01",)), tmp_path / "run"
    assert _train_cli("cae2d", str(root), "--sensor", "auto", "--batch-size", "1", "--out", str(out)) == 0
    assert "sequences 00,01 (4 scans)" in weights_meta(out / "cae2d.pt")["data"]  # every sequence of the root
    ring = weights_meta(out / "cae2d.pt")["ring"]
    assert ring["sensor"] == "auto" and ring["inferred"]["beams"] == 16
    assert (ring["projection"]["beams"], ring["projection"]["crop_rows"]) == (16, 16)


def test_cli_train_refuses_a_path_it_cannot_train_on_in_one_line(npy_folder, sample_root, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "notes.txt").write_text("not a scan")
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "notes.txt").write_text("not a scan")
    for argv, words in (
        ([str(tmp_path / "missing")], "not found"),
        ([str(tmp_path / "empty"), "--dataloader", "folder"], "no .bin/.pcd/.ply/.npy scan files"),
        ([str(tmp_path / "notes.txt")], "a file that is not a bag"),
        ([str(tmp_path / "docs")], "not a KITTI tree, a bag or a folder"),
        ([str(sample_root), "--kitti-root", str(sample_root)], "give a PATH or --kitti-root, not both"),
        ([str(sample_root / "sequences" / "00"), "--seqs", "00"], "give a PATH or --kitti-root/--seqs, not both"),
        ([str(npy_folder), "--ray"], "train --ray reads KITTI trees"),
        (["--dataloader", "folder"], "--dataloader needs a PATH"),
    ):
        out = tmp_path / "run"
        assert _train_cli("cae2d", *argv, "--out", str(out)) == 2, argv
        err = capsys.readouterr().err.strip()
        assert words in err and "\n" not in err, (argv, err)
        assert not out.exists()
    # the data is protected: no --out inside it
    assert _train_cli("cae2d", str(npy_folder), "--out", str(npy_folder / "run")) == 2
    assert "is inside the data of this run" in capsys.readouterr().err
    assert sorted(p.name for p in npy_folder.iterdir()) == ["000000.npy", "000001.npy", "000002.npy"]
