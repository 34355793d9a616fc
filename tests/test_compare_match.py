"""``caelo-graph compare`` and ``caelo-graph match --seqs``: the real commands on a few frames of the
bundled sample (and, marked ``shared``, of the developer set); the pooling of match summaries on
hand-built pairs with a known answer; one-line errors before anything runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from caelo_graph.commands.match import weights_overrides
from caelo_graph.io.kitti import has_gt_artifacts
from caelo_graph.runs.pairs import pool_summaries
from caelo_graph.runs.comparison import BACKENDS
from caelo_graph.errors import ConfigError
from caelo_graph.runs.pairs import summarize_pairs

CLI = [sys.executable, "-m", "caelo_graph.cli"]
METHODS = [*BACKENDS, "kiss_icp"]


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, cwd=cwd, timeout=600)


def one_error_line(res: subprocess.CompletedProcess, words: str) -> str:
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    errors = [ln for ln in res.stderr.strip().splitlines() if "error" in ln]
    assert len(errors) == 1 and words in errors[0], res.stderr
    return errors[0]


# -- compare ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_compare_on_sample_gives_every_back_end_and_kiss_icp(tmp_path: Path) -> None:
    out = tmp_path / "compare.json"
    res = run_cli("compare", "--frames", "0:3", "--no-progress", "--json", str(out))
    assert res.returncode == 0, res.stderr[-3000:]
    for name in METHODS:
        assert f"  {name} " in res.stdout
    assert "pooled over 1 clean KITTI sequences (00)" in res.stdout
    d = json.loads(out.read_text())
    seq = d["sequences"]["00"]
    assert seq["frames"] == 3 and seq["gt_artifact"] is False  # the sample is 00 frames 16-35: clean
    assert list(seq["methods"]) == METHODS
    for name, m in seq["methods"].items():
        assert m["frames"] == 3 and m["ate_m"] is not None and m["seconds"] >= 0, name
    assert seq["methods"]["kiss_icp"]["ate_m"] < 0.1 and seq["methods"]["backward"]["ate_m"] < 0.1
    # pooled over one sequence: that sequence's figures
    assert list(d["pooled"]["clean"]) == METHODS and d["pooled"]["gt_artifact"] == {}
    for name in METHODS:
        assert d["pooled"]["clean"][name]["ate_m"] == pytest.approx(seq["methods"][name]["ate_m"])


@pytest.mark.slow
def test_compare_several_sequences_without_kiss(tmp_path: Path) -> None:
    out = tmp_path / "compare.json"
    res = run_cli("compare", "--seqs", "00", "synthetic", "--set", "synthetic.frames=3", "--frames", "0:3",
                  "--no-kiss", "--no-progress", "--json", str(out))
    assert res.returncode == 0, res.stderr[-3000:]
    d = json.loads(out.read_text())
    assert list(d["sequences"]) == ["00", "synthetic"] and d["with_kiss_icp"] is False
    for seq in d["sequences"].values():
        assert list(seq["methods"]) == list(BACKENDS)
    assert "kiss_icp" not in res.stdout
    # the synthetic drive is not pooled with KITTI
    assert d["pooled"]["clean"]["f2f"]["sequences"] == 1 and "(00):" in res.stdout


@pytest.mark.parametrize("args, words", [
    (["--seqs", "42"], "sequence '42' not found"),
    (["--set", "matching.bogus=1"], "unknown config key 'matching.bogus'"),
])
def test_compare_bad_input_is_one_line_error(args: list[str], words: str) -> None:
    one_error_line(run_cli("compare", *args, "--no-progress"), words)


def test_compare_json_into_a_folder_is_refused(tmp_path: Path) -> None:
    one_error_line(run_cli("compare", "--json", str(tmp_path)), "is a folder; give a file name")


def test_compare_without_kiss_icp_says_how_to_install_it() -> None:
    code = ("import sys; sys.modules['kiss_icp'] = None; from caelo_graph import cli; "
            "sys.exit(cli.main(['compare', '--frames', '0:3', '--no-progress']))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    line = one_error_line(res, "pip install caelo-graph[peers]")
    assert "pip install kiss-icp" in line
    assert "sequence 00" not in res.stdout  # refused before the front end ran


# -- match ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_match_one_sequence_with_repeatability(tmp_path: Path) -> None:
    out = tmp_path / "match.json"
    res = run_cli("match", "--seq", "00", "--frames", "0:3", "--max-gap", "2", "--repeatability",
                  "--no-progress", "--json", str(out))
    assert res.returncode == 0, res.stderr[-3000:]
    d = json.loads(out.read_text())
    assert d["sequence"] == "00" and d["pairs"] == 3 and d["per_gap"]["2"]["pairs"] == 1
    assert d["weights"]["spec"] == "config" and d["weights"]["cae2d"]["shipped"] is True
    assert 10.0 < d["repeatability_pct"] <= 100.0
    assert "keypoint repeatability" in res.stdout and "geo deg" in res.stdout


@pytest.mark.slow
def test_match_seqs_on_sample_pools_to_the_sequence(tmp_path: Path) -> None:
    """One sequence pooled is that sequence; explicit weight files give the shipped weights' figures."""
    from caelo_graph.models.loading import WEIGHTS_DIR

    out = tmp_path / "match.json"
    weights = f"{WEIGHTS_DIR / 'cae2d.pt'},{WEIGHTS_DIR / 'cae3d.pt'}"
    res = run_cli("match", "--seqs", "00", "--frames", "0:3", "--max-gap", "2", "--weights", weights,
                  "--no-progress", "--json", str(out))
    assert res.returncode == 0, res.stderr[-3000:]
    d = json.loads(out.read_text())
    assert d["weights"]["spec"] == weights and d["weights"]["cae3d"]["path"] == str(WEIGHTS_DIR / "cae3d.pt")
    seq, pooled = d["sequences"]["00"], d["pooled"]["clean"]
    assert "gt_artifact" not in d["pooled"] and pooled["sequences"] == ["00"]
    for key in ("pairs", "success_pct", "rte_mean_m", "rre_mean_deg", "inlier_ratio_pct", "iterations_mean"):
        assert pooled[key] == pytest.approx(seq[key])
        assert pooled["per_gap"]["1"][key] == pytest.approx(seq["per_gap"]["1"][key])
    assert "pooled, clean sequences (00)" in res.stdout


@pytest.mark.slow
@pytest.mark.shared
def test_match_seqs_on_the_developer_set(shared_kitti_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "match.json"
    res = run_cli("match", "--kitti-root", str(shared_kitti_root), "--seqs", "01", "02", "08",
                  "--frames", "0:3", "--max-gap", "2", "--no-progress", "--json", str(out))
    assert res.returncode == 0, res.stderr[-3000:]
    d = json.loads(out.read_text())
    assert list(d["sequences"]) == ["01", "02", "08"]
    assert d["pooled"]["clean"]["sequences"] == ["01", "02"] and d["pooled"]["gt_artifact"]["sequences"] == ["08"]
    assert d["sequences"]["08"]["gt_artifact"] is True and d["sequences"]["01"]["gt_artifact"] is False
    clean = d["pooled"]["clean"]
    assert clean["pairs"] == 6 and clean["per_gap"]["1"]["pairs"] == 4 and clean["per_gap"]["2"]["pairs"] == 2
    assert clean == pool_summaries([d["sequences"]["01"], d["sequences"]["02"]], 2)
    assert "pooled, sequences with ground-truth artifacts (08)" in res.stdout
    # The artifact marking follows the original frame numbers (00 frames 0-15, 08 frames 0-9).
    from caelo_graph.io.kitti import SAMPLE_ROOT, KittiSequence
    from caelo_graph.sim.synthetic import SyntheticSequence

    assert has_gt_artifacts(KittiSequence(shared_kitti_root, "00"))
    assert has_gt_artifacts(KittiSequence(shared_kitti_root, "00", frames=slice(10, 20)))
    assert not has_gt_artifacts(KittiSequence(shared_kitti_root, "00", frames=slice(16, None)))
    assert has_gt_artifacts(KittiSequence(shared_kitti_root, "08"))
    assert not has_gt_artifacts(KittiSequence(shared_kitti_root, "01"))
    assert not has_gt_artifacts(KittiSequence(SAMPLE_ROOT, "00"))  # frames 16-35
    assert not has_gt_artifacts(SyntheticSequence(frames=2))


def _row(i: int, gap: int, rte: float, ok: bool = True, inlier: float = 0.5, iters: int = 100) -> dict:
    return dict(i=i, j=i + gap, gap=gap, rte=rte, rre=0.1 if ok else 5.0, geo=0.05, inlier_ratio=inlier,
                iterations=iters, ransac_ok=True, ms=1.0)


def test_pooling_means_over_the_successful_pairs_of_all_sequences() -> None:
    """Known answer: RTE pooled over the successes of both sequences, inliers over all pairs."""
    a = [_row(0, 1, 0.1, inlier=0.6), _row(1, 1, 0.3, inlier=0.6)]  # 2 successes, mean RTE 0.2
    b = [_row(0, 1, 0.4, inlier=0.2, iters=200), _row(1, 1, 3.0, ok=False, inlier=0.2, iters=200),
         _row(0, 2, 0.2, inlier=0.1, iters=300)]  # gap 1: 1 success of 2
    sa, sb = summarize_pairs(a, "a", 2), summarize_pairs(b, "b", 2)
    pooled = pool_summaries([sa, sb], 2)
    g1 = pooled["per_gap"]["1"]
    assert g1["pairs"] == 4 and g1["successes"] == 3 and g1["success_pct"] == pytest.approx(75.0)
    assert g1["rte_mean_m"] == pytest.approx((0.1 + 0.3 + 0.4) / 3)  # not (0.2 * 2 + 0.4 * 2) / 4
    assert g1["inlier_ratio_pct"] == pytest.approx(100.0 * (0.6 * 2 + 0.2 * 2) / 4)
    assert g1["iterations_mean"] == pytest.approx(150.0)
    assert pooled["per_gap"]["2"]["pairs"] == 1 and pooled["per_gap"]["2"]["rte_mean_m"] == pytest.approx(0.2)
    assert pooled["rte_mean_m"] == pytest.approx((0.1 + 0.3 + 0.4 + 0.2) / 4)
    # the same as summarising all the pairs at once
    every = summarize_pairs(a + b, "ab", 2)
    for key in ("pairs", "success_pct", "rte_mean_m", "rre_mean_deg", "rre_geodesic_mean_deg",
                "inlier_ratio_pct", "iterations_mean", "ransac_ms_mean"):
        assert pooled[key] == pytest.approx(every[key]), key
        for k in ("1", "2"):
            assert pooled["per_gap"][k][key] == pytest.approx(every["per_gap"][k][key]), (k, key)


def test_pooling_with_no_success_has_no_means() -> None:
    s = summarize_pairs([_row(0, 1, 3.0, ok=False)], "a", 1)
    pooled = pool_summaries([s, s], 1)
    assert pooled["pairs"] == 2 and pooled["success_pct"] == 0.0 and pooled["rte_mean_m"] is None
    assert pooled["inlier_ratio_pct"] == pytest.approx(50.0)


def test_weights_option() -> None:
    assert weights_overrides(None) == []
    assert weights_overrides("ours") == ["model.cae2d=cae2d.pt", "model.cae3d=cae3d_distilled.pt"]
    assert weights_overrides("table2") == ["model.cae2d=cae2d.pt", "model.cae3d=cae3d.pt"]
    authors = weights_overrides("authors")
    assert "model.cae2d=anchors_ported/cae2d_authors.pt" in authors
    assert "description.patch_layout=wrapped" in authors and "description.max_voxels=496" in authors
    assert weights_overrides("/a/2d.pt,/b/3d.pt") == ["model.cae2d=/a/2d.pt", "model.cae3d=/b/3d.pt"]
    for bad in ("mine", "a.pt,", "a,b,c"):
        with pytest.raises(ConfigError, match="--weights"):
            weights_overrides(bad)


def test_match_authors_weights_missing_is_one_line_error(tmp_path: Path) -> None:
    res = run_cli("match", "--weights", "authors", "--frames", "0:2", "--no-progress", cwd=tmp_path)
    one_error_line(res, "file not found; port them first: python scripts/import_keras_weights.py")


def test_match_seq_and_seqs_exclude_each_other() -> None:
    res = run_cli("match", "--seq", "00", "--seqs", "00")
    assert res.returncode == 2 and "not allowed with" in res.stderr


def test_seqs_all_is_every_sequence_under_the_root(kitti_tree, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    from argparse import Namespace

    from caelo_graph.io.kitti import ENV_ROOT

    monkeypatch.delenv(ENV_ROOT, raising=False)
    from caelo_graph.commands import compare, match
    from caelo_graph.config import load_config

    every = ["00", "01", "05", "10"]
    root = kitti_tree(tmp_path / "kitti", copies=every[1:])
    args = Namespace(seqs=["01", "all"], kitti_root=str(root))
    assert match._sequence_names(args, load_config()) == ["01", *[s for s in every if s != "01"]]
    assert compare._sequence_names(Namespace(seqs=None, kitti_root=str(root)), load_config()) == every
    assert compare._sequence_names(Namespace(seqs=None, kitti_root=None), load_config()) == [None]  # the sample
