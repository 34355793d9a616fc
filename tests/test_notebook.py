"""The back-end comparison notebook runs end to end (bundled sample + a short synthetic drive)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "backward_vs_smoothing.ipynb"


@pytest.mark.slow
def test_notebook_executes_without_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # the dev extra (pyproject) installs these with pytest: missing is a failure, not a skip
    import ipykernel  # noqa: F401
    import nbclient
    import nbformat

    # A kernel spec for this very interpreter, so the notebook sees the same environment.
    spec = tmp_path / "kernels" / "caelo-test"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "caelo-test", "language": "python",
    }))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path))
    monkeypatch.setenv("CAELO_NB_FAST", "1")
    monkeypatch.setenv("CAELO_NB_SYN_FRAMES", "30")
    monkeypatch.delenv("CAELO_KITTI_ROOT", raising=False)
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=900, kernel_name="caelo-test",
                                     resources={"metadata": {"path": str(NOTEBOOK.parent)}})
    client.execute()
    text = "\n".join(
        o.get("text", "") + str(o.get("data", {}).get("text/markdown", ""))
        for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
    )
    assert "lowest ATE with" in text and "graph_isam2" in text
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) >= 2  # the sample's and the synthetic drive's figures
    assert "Error" not in "".join(o.get("ename", "") for c in nb.cells for o in c.get("outputs", []))
    # The notebook took the short drive it was asked for, and the bundled sample
    assert "synthetic drive: 30 frames" in text and "KITTI sample 00[16:36]: 20 frames" in text
