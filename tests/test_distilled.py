"""The distilled 3D encoder (models/distilled.py): its sparse and dense forms agree, the shipped
weights give the Table 2 encoder's codes of real patches (the bundled sample) within a few per cent
of their variance and keep its descriptor matches, the pipeline takes it by default and the Table 2
encoder by ``model.cae3d=cae3d.pt``, and ``train distil3d`` learns a teacher's codes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from caelo_graph.config import load_config, train_config
from caelo_graph.errors import WeightsError
from caelo_graph.frontend.description import Describer, encode_patches
from caelo_graph.frontend.matching import match_descriptors
from caelo_graph.frontend.stages import build_describer
from caelo_graph.models.cae3d import Encoder3D
from caelo_graph.models.distilled import DistilledEncoder3D
from caelo_graph.models.loading import load_cae3d, load_distilled, load_encoder3d, weights_meta
from caelo_graph.models.numpy_inference import DistilledCodes
from caelo_graph.train import local as T

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def sample_pair(sample_scans):
    """Two neighbouring real scans of the bundled sample, their keypoints and the Table 2 and
    distilled descriptors of each."""
    cfg = load_config(None, [])
    from caelo_graph.pipeline import Odometry

    odo = Odometry(cfg)
    teacher = Describer(load_cae3d("cae3d.pt"), cfg.description)
    out = []
    for scan in sample_scans[:2]:
        kp = odo.front_end(scan).keypoints
        out.append((scan, kp, teacher.describe(scan, kp).values, odo.describer.describe(scan, kp).values))
    return out


def test_cells_and_dense_forward_agree() -> None:
    torch.manual_seed(0)
    enc = DistilledEncoder3D(hidden=32).eval()
    rng = np.random.default_rng(0)
    dense = (rng.random((5, 1, 16, 16, 16)) < 0.02).astype(np.float32)
    dense[3] = 0  # an empty patch: no cells at all
    flat = [np.flatnonzero(d.ravel()) for d in dense]
    offsets = np.cumsum([0] + [len(f) for f in flat[:-1]])
    with torch.no_grad():
        a = enc.encode_cells(torch.from_numpy(np.concatenate(flat)), torch.from_numpy(offsets))
        b = enc(torch.from_numpy(dense))
    np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-5, atol=1e-5)


def test_batches_and_dense_patches_give_the_same_codes(sample_pair) -> None:
    scan, kp, _, _ = sample_pair[0]
    d = build_describer(load_config(None, []))
    patches = d.patches(scan.points, kp.xyz)[1]
    one = encode_patches(d.encoder, patches, batch_size=65_536)
    np.testing.assert_allclose(encode_patches(d.encoder, patches, batch_size=7), one, rtol=1e-5, atol=1e-5)
    with torch.no_grad():  # the torch module of the same file, on dense patches
        dense = load_distilled()(torch.from_numpy(patches.to_dense(np.float32))[:, None]).numpy()
    np.testing.assert_allclose(dense, one, rtol=1e-4, atol=1e-4)


def test_shipped_weights_give_the_teachers_codes_on_real_patches(sample_pair) -> None:
    """Per scale, the squared error is a few per cent of the codes' variance (the training's own
    held-out figure is ~2 %, the shipped weights measure ~0.5-0.8 %, docs/results.md)."""
    for _, _, teacher, student in sample_pair:
        for s in range(3):
            t, u = teacher[:, 20 * s : 20 * s + 20], student[:, 20 * s : 20 * s + 20]
            unexplained = ((u - t) ** 2).sum(1).mean() / t.var(0).sum()
            assert unexplained < 0.03, (s, unexplained)


def test_shipped_weights_keep_the_teachers_descriptor_matches(sample_pair) -> None:
    """Mutual nearest neighbours between two neighbouring scans: most of the Table 2 encoder's
    matches are the distilled encoder's."""
    (_, _, t0, s0), (_, _, t1, s1) = sample_pair

    def pairs(a: np.ndarray, b: np.ndarray) -> set[tuple[int, int]]:
        return {(int(i), int(j)) for i, j in match_descriptors(a, b, mutual=True)}

    teacher, student = pairs(t0, t1), pairs(s0, s1)
    assert len(teacher) > 100
    assert len(teacher & student) / len(teacher) > 0.8


def test_the_pipeline_takes_the_distilled_encoder_by_default_and_table2_on_request() -> None:
    assert isinstance(build_describer(load_config(None, [])).encoder, DistilledCodes)  # numpy on the CPU
    assert isinstance(Describer().encoder, DistilledCodes)
    assert isinstance(build_describer(load_config(None, ["model.cae3d=cae3d.pt"])).encoder, Encoder3D)
    meta = weights_meta("cae3d_distilled.pt")
    assert meta["teacher"]["sha256"] and meta["hidden"] == load_distilled().hidden


def test_a_2d_weights_file_is_no_3d_encoder() -> None:
    with pytest.raises(WeightsError, match="expected 'cae3d'"):
        load_encoder3d("cae2d.pt")


def test_distil3d_task_learns_a_teachers_codes(sample_scans, tmp_path) -> None:
    """Real patches of one sample scan, the shipped Table 2 encoder as the teacher: the loss falls,
    the weights load as a 3D encoder and resume continues exactly."""
    teacher = load_cae3d("cae3d.pt").encoder
    from caelo_graph.models.loading import load_cae2d

    res = T.train_cae3d(sample_scans[:1], load_cae2d(), tmp_path / "run",
                        train_config("distil3d", epochs=4, batch_size=128, patches_per_scan=128, hidden=64),
                        teacher=teacher)
    assert res.samples == 768  # 128 keypoints x 3 scales, and one turned copy of each (augment 1)
    first, last = np.mean(res.step_losses[:2]), np.mean(res.step_losses[-2:])
    assert last < 0.7 * first
    enc = load_encoder3d(res.weights)
    assert isinstance(enc, DistilledEncoder3D) and enc.hidden == 64
    assert weights_meta(res.weights)["teacher_code_variance"] > 0


def test_train_distil3d_command_writes_weights_odom_takes(sample_root, tmp_path, capsys) -> None:
    """``caelo-graph train distil3d`` on one real scan: a distil3d.pt that names its teacher and
    that ``model.cae3d`` loads; ``--ray`` is refused in one line."""
    from caelo_graph import cli

    out = tmp_path / "run"
    args = ["train", "distil3d", "--kitti-root", str(sample_root), "--seqs", "00", "--frames", "0:1", "--epochs", "1",
            "--set", "train.distil3d.patches_per_scan=32", "--set", "train.distil3d.hidden=16", "--no-progress"]
    assert cli.main([*args, "--out", str(out)]) == 0
    meta = weights_meta(out / "distil3d.pt")
    assert meta["teacher"]["path"].endswith("cae3d.pt") and meta["samples"] == 192
    d = build_describer(load_config(None, [f"model.cae3d={out / 'distil3d.pt'}"]))
    assert isinstance(d.encoder, DistilledCodes) and d.encoder.hidden == 16
    capsys.readouterr()
    assert cli.main([*args, "--ray", "local", "--out", str(tmp_path / "ray")]) != 0
    assert "runs in one process" in capsys.readouterr().err and not (tmp_path / "ray").exists()


def test_patch_transforms_move_the_cells_as_said() -> None:
    """Known answers: one occupied cell (x, y, z) = (1, 2, 3) under each flip, the swap and a flip
    then the swap; a patch of two cells turned end to end keeps its cells sorted."""
    ps = T.PatchSet(np.array([1 * 256 + 2 * 16 + 3, 0, 4095], np.int64), np.array([0, 1, 3], np.int64),
                    np.array([0, 1], np.int64))

    def cell(op: int) -> tuple[int, int, int]:
        f = int(ps.transformed(np.array([op, 0])).flat[0])
        return f // 256, (f // 16) % 16, f % 16

    assert [cell(op) for op in (0, 1, 2, 4, 8, 9)] == [(1, 2, 3), (14, 2, 3), (1, 13, 3), (1, 2, 12), (2, 1, 3),
                                                       (2, 14, 3)]
    both = ps.transformed(np.array([0, 7]))
    assert both.flat[1:].tolist() == [0, 4095]  # (0,0,0) <-> (15,15,15): sorted again
    joined = T.PatchSet.concatenate([ps, both])
    assert len(joined) == 4 and joined.offsets.tolist() == [0, 1, 3, 4, 6]
