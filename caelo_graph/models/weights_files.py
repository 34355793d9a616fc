"""The weights files' names, sizes and digests, without torch (a CPU run reads the shipped CAEs
through :mod:`caelo_graph.models.numpy_inference`; :mod:`caelo_graph.models.loading` loads them
into torch modules)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from caelo_graph.errors import WeightsError

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


# cae2d_16: rings of <= 24 beams (sensors.ring_weights); cae3d_distilled: the default 3D encoder,
# distilled from cae3d.pt (models/distilled.py).
SHIPPED = ("cae2d.pt", "cae3d.pt", "cae2d_16.pt", "cae3d_distilled.pt")
#: The largest weights file read (bytes): the shipped ones are 28 kB and 3.6 MB; anything near
#: this is no CAE's weights, and is refused before it is hashed or loaded.
MAX_WEIGHTS_BYTES = 1 << 30


def check_weights_size(path: Path) -> int:
    """The size of the weights file at ``path``; a one-line :class:`WeightsError` above
    :data:`MAX_WEIGHTS_BYTES`."""
    size = path.stat().st_size
    if size > MAX_WEIGHTS_BYTES:
        raise WeightsError(f"{path}: {size / 2**30:.1f} GiB is no CAE weights file "
                           f"(at most {MAX_WEIGHTS_BYTES / 2**30:g} GiB is read)")
    return size


def resolve_weights(name_or_path: str | Path) -> Path:
    """Where the weights come from: a bare shipped name (``"cae2d.pt"``, ``"cae3d.pt"``) is the
    shipped file; anything else is a path (``./cae2d.pt``, ``runs/cae2d/cae2d.pt``, ``~/w.pt``).

    A file in the working directory is never picked up in place of the shipped weights: to use
    one, name it as a path (``./cae2d.pt``). Returns an absolute path; raises
    :class:`WeightsError` for a bare name that is not shipped.
    """
    text = str(name_or_path)
    if isinstance(name_or_path, str) and os.sep not in text and not text.startswith("~"):
        if text not in SHIPPED:
            raise WeightsError(
                f"{text}: not a shipped weights name ({', '.join(SHIPPED)}); "
                f"give a path such as ./{text} for a file of your own"
            )
        return WEIGHTS_DIR / text
    return Path(os.path.abspath(Path(text).expanduser()))


def weights_record(path: str | Path) -> dict[str, Any]:
    """Path, size and SHA-256 of a weights file, for a run's metrics.json (hashed in 1 MiB
    chunks; a file over :data:`MAX_WEIGHTS_BYTES` is a :class:`WeightsError`)."""
    import hashlib

    p = Path(path)
    size = digest = None
    if p.is_file():
        size = check_weights_size(p)
        with p.open("rb") as f:
            digest = hashlib.file_digest(f, "sha256").hexdigest()
    return {"path": str(p), "bytes": size, "sha256": digest, "shipped": p.parent == WEIGHTS_DIR}
