"""Pipeline configuration: one frozen dataclass per stage, nested in :class:`PipelineConfig`.

Defaults live here; ``configs/default.yaml`` mirrors them field for field. YAML files and
``--set section.key=value`` override them; an unknown key is a :class:`ConfigError`.
Each stage receives only its own section.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

from caelo_graph.errors import ConfigError


@dataclass(frozen=True)
class DataConfig:
    """Where scans come from.

    kitti_root: KITTI odometry root (``sequences/``, ``poses/``); empty means the bundled sample,
        or ``$CAELO_KITTI_ROOT`` when set.
    vertical_correction_deg: KITTI's intrinsic-calibration fix of section 4 of the paper: each point
        is rotated about the axis perpendicular to its azimuth by this angle (the paper: 0.22 deg).
        Default 0.22, as the paper and KISS-ICP do for KITTI; set 0 for other data.
    """

    kitti_root: str = ""
    vertical_correction_deg: float = 0.22


@dataclass(frozen=True)
class ProjectionConfig:
    """Spherical ring of the HDL-64E (eq. 1-2): 64 beams + 5 safety rows, 0.2 deg azimuth."""

    rows: int = 69
    cols: int = 1800
    fov_up_deg: float = 2.0
    fov_down_deg: float = -24.8
    beams: int = 64
    crop_rows: int = 64
    crop_cols: int = 1792


@dataclass(frozen=True)
class DetectionConfig:
    """Interest points (eq. 3-5) and EIPs (section 4.3)."""

    window_half: int = 1          # h: the (2h+1)^2 neighbourhood of eq. 4
    min_valid_neighbours: int = 5
    border: int = 8
    score_threshold: float = 0.2  # delta
    max_keypoints: int = 1024     # N_delta
    min_range_m: float = 10.0     # sigma
    eip_half: int = 7             # h_E


@dataclass(frozen=True)
class DescriptionConfig:
    """Multi-resolution occupancy voxel patches (section 3.3) and the 3D CAE encoder."""

    voxel_sizes_m: tuple[float, float, float] = (0.02, 0.16, 0.64)
    patch_size: int = 16
    batch_size: int = 1024
    # "auto": bfloat16 for the encoder's dense layers where the hardware computes it natively
    # (x86 AVX512-BF16 / AMX, or a CUDA GPU with bf16), else float32. Table 3 and ATE measured
    # the same either way (README); "float32" gives the exact codes.
    dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    patch_layout: Literal["centred", "wrapped"] = "centred"  # "wrapped": the authors' code layout
    max_voxels: int = 0  # 0: all occupied voxels; the authors kept the 496 nearest


@dataclass(frozen=True)
class MatchingConfig:
    """Descriptor matching and RANSAC (section 4.2)."""

    mutual: bool = False
    inlier_threshold_m: float = 1.0
    min_iterations: int = 100
    max_iterations: int = 10000
    confidence: float = 0.999
    min_inliers: int = 8
    refine_scale_m: float = 0.15  # Cauchy IRLS refit on the inliers; 0: plain least squares
    refine_iterations: int = 10
    seed: int = 0


@dataclass(frozen=True)
class KeyframeConfig:
    """Keyframes by matching-pair transfer (eq. 6)."""

    max_gap: int = 20
    min_gap: int = 1


@dataclass(frozen=True)
class RegistrationConfig:
    """EIP ICP between keyframes (section 3.4, eq. 7)."""

    enabled: bool = True
    initial_threshold_m: float = 1.0
    decay: float = 0.9
    min_threshold_m: float = 0.1  # floor of the eq. 7 schedule (see registration.threshold_schedule)
    max_iterations: int = 50
    use_ground_planes: bool = True
    ground_voxel_m: float = 0.5
    max_correction_deg: float = 10.0
    max_correction_m: float = 5.0
    metric: Literal["plane", "point"] = "plane"  # the paper: point-to-point; plane measured ~4x better
    min_correspondences: int = 30


@dataclass(frozen=True)
class BackendConfig:
    """Back end: the paper's backward update, a GTSAM factor graph, or none."""

    kind: Literal["backward", "graph", "none"] = "backward"  # measured best: see README
    backward_form: Literal["paper", "code"] = "paper"
    graph_solver: Literal["batch", "isam2"] = "batch"
    robust_kernel: Literal["none", "huber", "cauchy"] = "none"  # see README: Huber/Cauchy measured worse
    robust_k: float = 1.345


@dataclass(frozen=True)
class ModelConfig:
    """Which trained weights to use: names of files in ``caelo_graph/models/weights`` or paths."""

    cae2d: str = "cae2d.pt"
    cae3d: str = "cae3d.pt"
    device: str = "cpu"
    # Frames whose front end (detection + description) runs at once, each in its own thread
    # (Odometry.register_frames); 0: 2 on a CPU with >= 2 cores, else 1.
    frame_workers: int = 0
    threads: int = 0  # torch threads during a run; 0: the CPU count / frame_workers


@dataclass(frozen=True)
class SyntheticConfig:
    """The simulated HDL-64E drive (``--seq synthetic``)."""

    frames: int = 100
    seed: int = 0
    range_noise_m: float = 0.01


@dataclass(frozen=True)
class PipelineConfig:
    data: DataConfig = field(default_factory=DataConfig)
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    description: DescriptionConfig = field(default_factory=DescriptionConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)


def _coerce(value: Any, current: Any, where: str) -> Any:
    """Convert a YAML / --set value to the type of the default it replaces."""
    try:
        if isinstance(current, bool):
            if isinstance(value, str):
                low = value.strip().lower()
                if low in ("true", "1", "yes", "on"):
                    return True
                if low in ("false", "0", "no", "off"):
                    return False
                raise ValueError(value)
            return bool(value)
        if isinstance(current, int):
            return int(value)
        if isinstance(current, float):
            return float(value)
        if isinstance(current, tuple):
            if isinstance(value, str):
                value = yaml.safe_load(value)
            return tuple(type(current[0])(v) for v in value)
        if isinstance(current, str):
            return str(value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"config {where}: cannot read {value!r} as {type(current).__name__}") from err
    return value


def _apply(obj: Any, overrides: dict[str, Any], prefix: str = "") -> Any:
    known = {f.name: f for f in fields(obj)}
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        where = f"{prefix}{key}"
        if key not in known:
            raise ConfigError(f"unknown config key '{where}' (known: {', '.join(known)})")
        current = getattr(obj, key)
        if is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"config section '{where}' must be a mapping")
            changes[key] = _apply(current, value, where + ".")
        else:
            changes[key] = _coerce(value, current, where)
    return dataclasses.replace(obj, **changes)


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """``["a.b=v", ...]`` -> nested dict; values parsed as YAML scalars."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got '{item}'")
        key, raw = item.split("=", 1)
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = yaml.safe_load(raw) if raw.strip() else ""
    return out


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> PipelineConfig:
    """Defaults, then the YAML file at ``path`` (if any), then ``--set`` overrides."""
    cfg = PipelineConfig()
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: config file not found")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as err:
            raise ConfigError(f"{p}: not valid YAML ({str(err).splitlines()[0]})") from err
        if not isinstance(data, dict):
            raise ConfigError(f"{p}: top level must be a mapping")
        cfg = _apply(cfg, data)
    return _apply(cfg, parse_set(overrides))


def config_to_dict(cfg: Any) -> dict[str, Any]:
    out = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = config_to_dict(v) if is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def dump_config(cfg: PipelineConfig, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
