"""The shipped CAEs' inference without torch (models/numpy_inference.py): the weights reader gives
torch's tensors and refuses what is not a plain weights file; the response layer and the distilled
encoder give the torch modules' outputs on real sample scans within float32 tolerance; layer 1's
kernel and its sparse-product fallback give the same bits; a CPU run imports no torch."""

from __future__ import annotations

import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from caelo_graph.errors import WeightsError
from caelo_graph.frontend.projection import cae_inputs, project_scan
from caelo_graph.models.loading import WEIGHTS_DIR, load_cae2d, load_distilled
from caelo_graph.models.numpy_inference import (
    DistilledCodes,
    ResponseLayer,
    load_distilled_codes,
    load_response_layer,
    read_torch_weights,
)

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("name", ["cae2d.pt", "cae2d_16.pt", "cae3d_distilled.pt", "cae3d.pt"])
def test_the_reader_gives_torchs_tensors(name: str) -> None:
    ours = read_torch_weights(WEIGHTS_DIR / name)
    theirs = torch.load(WEIGHTS_DIR / name, map_location="cpu", weights_only=True)
    assert ours["arch"] == theirs["arch"] and ours["meta"] == theirs["meta"]
    assert set(ours["state_dict"]) == set(theirs["state_dict"])
    for key, t in theirs["state_dict"].items():
        np.testing.assert_array_equal(ours["state_dict"][key], t.numpy())


def test_the_reader_refuses_code_and_strangers(tmp_path: Path) -> None:
    """A pickle that would call a function (os.system) is refused in one line, without running it;
    so are a file that is no archive and an archive of another architecture."""
    marker = tmp_path / "ran"

    class Planted:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    bad = tmp_path / "planted.pt"
    torch.save({"arch": "cae2d", "state_dict": {}, "x": Planted()}, bad)
    with pytest.raises(WeightsError, match="not allowed"):
        read_torch_weights(bad)
    assert not marker.exists()
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\0" * 100)
    with pytest.raises(WeightsError, match="not a readable"):
        read_torch_weights(junk)
    with pytest.raises(WeightsError, match="expected 'cae2d'"):
        ResponseLayer.from_file(WEIGHTS_DIR / "cae3d_distilled.pt")
    with pytest.raises(WeightsError, match="expected 'distil3d'"):
        load_distilled_codes("cae3d.pt")
    with zipfile.ZipFile(tmp_path / "empty.pt", "w") as z:
        z.writestr("a/data.pkl", pickle.dumps({"arch": "cae2d"}))
    with pytest.raises(WeightsError, match="no state_dict"):
        read_torch_weights(tmp_path / "empty.pt")


@pytest.mark.parametrize("name", ["cae2d.pt", "cae2d_16.pt"])
def test_the_response_layer_is_torchs(sample_scans, name: str) -> None:
    torch_model, numpy_model = load_cae2d(name), load_response_layer(name)
    x = cae_inputs([project_scan(s.points) for s in sample_scans[:2]])
    with torch.inference_mode():
        want = torch_model.response_channels_last(torch.from_numpy(x)).numpy()
    got = numpy_model.response_channels_last(x)
    assert got.shape == want.shape and got.flags.c_contiguous
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    np.testing.assert_array_equal(numpy_model.response_channels_last(x[1:]), got[1:])  # batch-free


def test_the_distilled_codes_are_torchs_and_both_layer1_paths_agree(sample_scans) -> None:
    from caelo_graph import kernels as K
    from caelo_graph.config import load_config
    from caelo_graph.frontend.patches import SparsePatches
    from caelo_graph.frontend.stages import build_describer, build_detector

    cfg = load_config(None, [])
    scan = sample_scans[0]
    kps = build_detector(cfg).detect(scan)[0]
    parts = [p for p, _ in build_describer(cfg).distinct_patches(scan.points, kps.xyz)]
    sp = SparsePatches.concatenate(parts)
    starts = np.searchsorted(sp.patch, np.arange(sp.count + 1))
    ours, theirs = load_distilled_codes(), load_distilled()
    want = theirs.codes(sp.flat, starts)
    got = ours.codes(sp.flat, starts)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    flat = np.ascontiguousarray(sp.flat, dtype=np.int64)
    if K.nb is not None:
        np.testing.assert_array_equal(ours.layer1(flat, starts, K.load(True)), ours.layer1(flat, starts))
        np.testing.assert_array_equal(ours.codes(sp.flat, starts, kernels=K.load(True)), got)
    # an empty patch: the bias's code
    empty = ours.codes(np.zeros(0, np.int64), np.zeros(2, np.int64))
    with torch.no_grad():
        np.testing.assert_allclose(empty, theirs(torch.zeros(1, 1, 16, 16, 16)).numpy(), atol=1e-5)
    assert isinstance(ours, DistilledCodes) and ours.hidden == theirs.hidden


def test_a_cpu_run_imports_no_torch(sample_root: Path, tmp_path: Path) -> None:
    """The default odometry on the CPU (two sample scans, through the second scan's kernels) and
    the Table 2 encoder on request, which does import torch."""
    code = (
        "import sys\n"
        "from caelo_graph.config import load_config\n"
        "from caelo_graph.io.kitti import KittiSequence\n"
        "from caelo_graph.pipeline import Odometry\n"
        f"seq = KittiSequence({str(sample_root)!r}, '00', frames=slice(0, 3))\n"
        "odo = Odometry(load_config(None, sys.argv[1:]))\n"
        "poses = list(odo.register_frames(seq))\n"
        "print(len(poses), 'torch' in sys.modules)\n"
    )
    for sets, torch_loaded in (([], "False"), (["model.cae3d=cae3d.pt"], "True")):
        out = subprocess.run([sys.executable, "-c", code, *sets], capture_output=True, text=True, check=True)
        assert out.stdout.split() == ["3", torch_loaded], out.stderr[-2000:]
