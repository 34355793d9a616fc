"""Load and save the project's CAE weights (``models/weights/*.pt``), with one-line errors.

A weights file is a ``torch.save`` of ``{"arch": "cae2d" | "cae3d" | "distil3d", "activation": str,
"state_dict": ..., "meta": {...}}``. ``meta`` records how the weights were trained.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from caelo_graph.errors import WeightsError
from caelo_graph.models.cae2d import CAE2D
from caelo_graph.models.cae3d import CAE3D, Encoder3D
from caelo_graph.models.distilled import DistilledEncoder3D

from caelo_graph.models.weights_files import (  # noqa: F401 - re-exported
    MAX_WEIGHTS_BYTES,
    SHIPPED,
    WEIGHTS_DIR,
    check_weights_size,
    resolve_weights,
    weights_record,
)


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """``torch.save`` through :func:`caelo_graph.io.files.atomic_path`: never half-written."""
    from caelo_graph.io.files import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return path


def save_weights(model: nn.Module, path: str | Path, arch: str, meta: dict[str, Any] | None = None) -> Path:
    """Atomic save: a temporary file in the same folder, then ``os.replace``."""
    activation = getattr(getattr(model, "encoder", model), "activation", "relu")
    payload = {
        "arch": arch,
        "activation": activation,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": meta or {},
    }
    return atomic_torch_save(payload, path)


def _load(name_or_path: str | Path, arch: str, model: nn.Module, device: str) -> tuple[nn.Module, dict]:
    path = resolve_weights(name_or_path)
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found")
    check_weights_size(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file is the same user error
        raise WeightsError(f"{path}: not a readable torch weights file ({type(err).__name__})") from err
    if not isinstance(payload, dict) or "state_dict" not in payload:
        raise WeightsError(f"{path}: not a caelo-graph weights file (no state_dict)")
    if payload.get("arch") != arch:
        raise WeightsError(f"{path}: holds '{payload.get('arch')}' weights, expected '{arch}'")
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as err:
        first = str(err).strip().splitlines()
        detail = first[1].strip() if len(first) > 1 else first[0]
        raise WeightsError(f"{path}: does not fit the {arch} architecture ({detail})") from err
    model.to(device).eval()
    return model, payload.get("meta", {})


def load_cae2d(name_or_path: str | Path = "cae2d.pt", device: str = "cpu") -> CAE2D:
    """The Table 1 network with trained weights (the shipped ones by default)."""
    model, _ = _load(name_or_path, "cae2d", CAE2D(), device)
    return model  # type: ignore[return-value]


def load_cae3d(name_or_path: str | Path = "cae3d.pt", device: str = "cpu") -> CAE3D:
    """The Table 2 network with trained weights; the activation is read from the file."""
    path = resolve_weights(name_or_path)
    activation = "relu"
    if path.is_file():
        check_weights_size(path)
        try:
            activation = torch.load(path, map_location="cpu", weights_only=True).get("activation", "relu")
        except Exception:  # noqa: BLE001 - _load reports it
            pass
    model, _ = _load(name_or_path, "cae3d", CAE3D(activation=activation), device)
    return model  # type: ignore[return-value]


def _payload(path: Path) -> dict[str, Any]:
    """The weights file's dict, or {} where it cannot be read (``_load`` reports that)."""
    if not path.is_file():
        return {}
    check_weights_size(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - _load reports it
        return {}
    return payload if isinstance(payload, dict) else {}


def load_distilled(name_or_path: str | Path = "cae3d_distilled.pt", device: str = "cpu") -> DistilledEncoder3D:
    """The distilled 3D encoder (:mod:`caelo_graph.models.distilled`); its width is read from the file."""
    path = resolve_weights(name_or_path)
    weight = _payload(path).get("state_dict", {}).get("cells.weight")
    hidden = int(weight.shape[1]) if isinstance(weight, torch.Tensor) and weight.ndim == 2 else 256
    model, _ = _load(name_or_path, "distil3d", DistilledEncoder3D(hidden), device)
    return model  # type: ignore[return-value]


def load_encoder3d(name_or_path: str | Path, device: str = "cpu") -> Encoder3D | DistilledEncoder3D:
    """The 3D encoder a weights file holds, by its ``arch``: the Table 2 encoder of a ``cae3d``
    file (``load_cae3d(...).encoder``) or a ``distil3d`` file's distilled encoder."""
    arch = _payload(resolve_weights(name_or_path)).get("arch")
    if arch == "distil3d":
        return load_distilled(name_or_path, device)
    return load_cae3d(name_or_path, device).encoder


def weights_meta(name_or_path: str | Path) -> dict[str, Any]:
    path = resolve_weights(name_or_path)
    check_weights_size(path)
    payload = torch.load(path, map_location="cpu", weights_only=True)
    return dict(payload.get("meta", {}))
