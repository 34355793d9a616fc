"""Pipeline configuration: one frozen dataclass per stage, nested in :class:`PipelineConfig`.

Defaults live here; ``configs/default.yaml`` mirrors them field for field. YAML files and
``--set section.key=value`` override them; an unknown key is a :class:`ConfigError`.
:func:`load_config` also validates every value before it returns (:func:`validate_config`):
``Literal`` options, integers, finite floats, the ranges of ``_RULES``, the orderings of
``_ORDERED`` and ``model.device``, so that a bad value fails before any frame is processed.
Each stage receives only its own section.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import re
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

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
    """Spherical ring of the HDL-64E (eq. 1-2): 64 beams + 5 safety rows, 0.2 deg azimuth.

    max_range_m: points farther than this from the sensor (metres) are no LiDAR returns and are
        dropped by every stage (``projection.in_range``); 1 km is far beyond any spinning LiDAR.
    """

    rows: int = 69
    cols: int = 1800
    fov_up_deg: float = 2.0
    fov_down_deg: float = -24.8
    beams: int = 64
    crop_rows: int = 64
    crop_cols: int = 1792
    max_range_m: float = 1000.0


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
    """Descriptor matching and RANSAC (section 4.2).

    point_sigma_floor_m: floor (metres) of the per-coordinate point sigma behind a RANSAC edge's
        information (the RMS of its inlier residuals): a handful of lucky inliers never claims
        centimetre accuracy (the HDL-64E's range noise is ~2 cm; see matching.match_frames).
    """

    mutual: bool = False
    inlier_threshold_m: float = 1.0
    min_iterations: int = 100
    max_iterations: int = 10000
    confidence: float = 0.999
    min_inliers: int = 8
    refine_scale_m: float = 0.15  # Cauchy IRLS refit on the inliers; 0: plain least squares
    refine_iterations: int = 10
    seed: int = 0
    point_sigma_floor_m: float = 0.05
    max_step_change_m: float = 0.3  # refuse a RANSAC step this far off the prediction (0: off; pipeline)
    max_step_change_deg: float = 2.0


@dataclass(frozen=True)
class KeyframeConfig:
    """Keyframes by matching-pair transfer (eq. 6)."""

    max_gap: int = 20
    min_gap: int = 1


@dataclass(frozen=True)
class RegistrationConfig:
    """EIP ICP between keyframes (section 3.4, eq. 7).

    ground_z_max_m: ground points for the section 4.3 plane terms are those with z below this in
        the LiDAR frame (metres). -1.2 fits KITTI's HDL-64E, mounted 1.73 m above the road; set it
        about 0.5 m above the road for another mounting height.
    point_sigma_floor_m: floor (metres) of the per-coordinate point sigma behind a refined edge's
        information (the RMS of its final EIP residuals; the HDL-64E's range noise is ~2 cm).
    """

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
    ground_z_max_m: float = -1.2
    point_sigma_floor_m: float = 0.02


@dataclass(frozen=True)
class BackendConfig:
    """Back end: the paper's backward update, a GTSAM factor graph, or none.

    relinearize_threshold: iSAM2 (``graph_solver="isam2"``) relinearises a variable when its
        tangent update exceeds this (rad / m); iSAM2 and batch then agree to about its square
        times the problem's scale (see backend.graph.PoseGraph).
    prediction_sigma_rot_rad, prediction_sigma_trans_m: standard deviations (rad for each of
        rx, ry, rz; metres for each of tx, ty, tz) of the weak factor the graph keeps for a frame
        pair whose RANSAC failed and which carries a constant-velocity prediction instead
        (backend.noise.prediction_information).
    loop_kernel, loop_kernel_k: the robust kernel of the loop-closure factors and its threshold on
        a loop's whitened error (sigmas of the loop's information). DCS (dynamic covariance
        scaling, the closed form of switchable constraints) counts a loop within ``loop_kernel_k``
        sigmas in full and switches off one far beyond; it works in batch and in iSAM2. The
        threshold must exceed the drift at loop time in the loop's sigmas. See
        backend.graph ("why DCS") for the choice and the alternatives.
    """

    kind: Literal["backward", "graph", "none"] = "backward"  # measured best: see README
    backward_form: Literal["paper", "code"] = "paper"
    graph_solver: Literal["batch", "isam2"] = "batch"
    robust_kernel: Literal["none", "huber", "cauchy"] = "none"  # see README: Huber/Cauchy measured worse
    robust_k: float = 1.345
    relinearize_threshold: float = 0.01
    prediction_sigma_rot_rad: float = 0.05
    prediction_sigma_trans_m: float = 1.0
    loop_kernel: Literal["none", "huber", "cauchy", "geman_mcclure", "dcs"] = "dcs"
    loop_kernel_k: float = 30.0


@dataclass(frozen=True)
class ModelConfig:
    """Which trained weights to use (names of files in ``caelo_graph/models/weights`` or paths)
    and where the networks run.

    device: ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"auto"``. :func:`load_config` resolves
        ``"auto"`` to ``"cuda"`` when ``torch.cuda.is_available()``, else ``"cpu"``, so the rest of
        the code (and the dumped config) sees a concrete device; a CUDA device that torch cannot
        see is a :class:`ConfigError` at load (see :func:`check_device`).
    """

    cae2d: str = "cae2d.pt"
    cae3d: str = "cae3d.pt"
    device: str = "cpu"
    # Frames whose front end (detection + description) runs at once, each in its own thread
    # (Odometry.register_frames); 0: 2 on a CPU with >= 2 cores, else 1.
    frame_workers: int = 0
    threads: int = 0  # torch threads during a run; 0: the CPU count / frame_workers


@dataclass(frozen=True)
class LoopConfig:
    """Loop closure over keyframes (``odom --loops``; caelo_graph.loops.detector, whose docstring gives the
    method and the reasons for these defaults).

    enabled: search for loops (``--loops`` sets it; needs ``backend.kind: graph``).
    context_source: what the polar place context is built from: the keyframe's EIPs (default) or
        all its scan points (Scan Context's choice).
    rings, sectors, max_range_m: the context's bins (range rings out to ``max_range_m``, azimuth
        sectors; 60 sectors = 6 deg yaw steps).
    sensor_height_m: the sensor's height above the road, the context's zero (KITTI: 1.73 m).
    skip_recent_s: keyframes younger than this (seconds) are never candidates.
    prior_radius_m, prior_drift: a candidate's odometry position must lie within
        ``prior_radius_m + prior_drift * distance travelled since it`` of the query's.
    retrieval_candidates: nearest ring keys scored by the full context distance;
        verify_candidates: of those, at most this many below ``max_context_distance`` are verified.
    redescribe_above_deg: a yaw hypothesis beyond this gets a second description of the query,
        rotated by it.
    second_yaw: when RANSAC fails at the context's best yaw, try the best one >= 90 deg from it
        (a street seen the other way looks much the same: loops.other_shift).
    min_inliers, min_overlap, max_rms_m, overlap_gate_m: acceptance (RANSAC inliers; the ICP's
        fraction of voxelised EIPs within ``overlap_gate_m`` after the fit, and their RMS).
    max_distance_m: a verified loop whose two sensors are farther apart than this is refused.
    sigma_floor_rot_rad, sigma_floor_trans_m: added to the verification's covariance in the loop
        edge's information (loops.loop_information): what a scan-to-scan EIP ICP cannot see (the
        two scans' sampling of the scene); the ICP's own information treats its points as
        independent and claims sub-millimetre sigmas. See loops.loop_information for the values.
    reanchor: re-anchor each verified loop on the nearest pair of scans: the frames of the
        searching keyframe's window against the candidate keyframe and its satellites (loops,
        step 5).
    reanchor_neighbours: re-anchoring also reaches the scans of this many database entries on
        either side of the verified one (the earlier pass's neighbouring keyframes and their
        satellites, placed by the odometry between them; 0: the verified entry only).
    track: follow a verified revisit to the next keyframe: the pose verified at the previous
        keyframe, carried on by the odometry, is re-anchored as a verified pair would be (loops,
        step 6), and the revisit goes on while its loops verify.
    satellites: EIP-only database entries kept per keyframe for the frames between it and the
        keyframe before it (evenly spread; 0: none), so that loops also reach the frames between
        keyframes of the earlier pass (loops, step 5).
    database_keypoints, database_voxel_m: what the database keeps per keyframe (the best keypoints
        by score; the EIPs voxelised at this size).
    database_budget_bytes: the most a keyframe's entry keeps, satellites included (the issue's
        100 KB); the satellites are thinned to fit (loops.LoopDetector._within_budget).
    """

    enabled: bool = False
    context_source: Literal["eips", "points"] = "eips"
    rings: int = 20
    sectors: int = 60
    max_range_m: float = 80.0
    sensor_height_m: float = 1.73
    skip_recent_s: float = 30.0
    prior_radius_m: float = 15.0
    prior_drift: float = 0.1
    retrieval_candidates: int = 10
    verify_candidates: int = 2
    max_context_distance: float = 0.55
    redescribe_above_deg: float = 30.0
    second_yaw: bool = True
    min_inliers: int = 30
    min_overlap: float = 0.35
    max_rms_m: float = 0.3
    overlap_gate_m: float = 0.5
    max_distance_m: float = 4.5
    sigma_floor_rot_rad: float = 0.001
    sigma_floor_trans_m: float = 0.01
    reanchor: bool = True
    reanchor_neighbours: int = 1
    track: bool = True
    satellites: int = 1
    database_keypoints: int = 448
    database_voxel_m: float = 0.5
    database_budget_bytes: int = 100_000


@dataclass(frozen=True)
class SyntheticConfig:
    """The simulated HDL-64E drive (``--seq synthetic``, ``caelo-graph synth``).

    route: the drive's shape (see :mod:`caelo_graph.sim.synthetic`): ``open`` (a street network that
        never comes back), ``loop`` (a closed circuit of >= 300 m, driven round and round) or
        ``reverse`` (out along a street, a turnaround, back on the opposite lane, and so on).
    """

    frames: int = 100
    seed: int = 0
    range_noise_m: float = 0.01
    route: Literal["open", "loop", "reverse"] = "open"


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
    loops: LoopConfig = field(default_factory=LoopConfig)


# --- Validation: the few rules a value must meet (applied by load_config / validate_config) ---


@dataclass(frozen=True)
class _Range:
    """Allowed numbers: ``lo`` up to ``hi`` (``None``: unbounded), each end open or closed."""

    lo: float
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, x: float) -> bool:
        if x < self.lo or (self.lo_open and x == self.lo):
            return False
        return self.hi is None or x < self.hi or (not self.hi_open and x == self.hi)

    def __str__(self) -> str:
        def text(x: float) -> str:  # 1000000, not 1e+06
            return str(int(x)) if float(x).is_integer() else f"{x:g}"

        if self.hi is None:
            return f"{'>' if self.lo_open else '>='} {text(self.lo)}"
        left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
        return f"in {left}{text(self.lo)}, {text(self.hi)}{right}"


_POSITIVE = _Range(0, lo_open=True)
_NON_NEGATIVE = _Range(0)
_AT_LEAST_1 = _Range(1)

#: Range of each numeric field where a value outside it is nonsense (for a tuple: of each item).
#: Every float must also be finite. Fields not listed take any finite value of their type. The
#: upper bounds of sizes and counts lie far beyond what any sensor or run needs, and keep a typo
#: (``cols=10000000``, ``max_iterations=1000000000``) from allocating gigabytes or running for hours.
_RULES: dict[str, _Range] = {
    "projection.rows": _Range(0, 1024, lo_open=True),  # upper bounds: far beyond any sensor (128 beams)
    "projection.cols": _Range(0, 16_384, lo_open=True),  # 0.022 deg; the finest spinning LiDAR ~0.08
    "projection.beams": _Range(2),  # the row height divides by beams - 1
    "projection.crop_rows": _POSITIVE,
    "projection.crop_cols": _POSITIVE,
    "projection.max_range_m": _POSITIVE,
    "detection.window_half": _AT_LEAST_1,
    "detection.border": _NON_NEGATIVE,
    "detection.eip_half": _NON_NEGATIVE,
    "detection.max_keypoints": _Range(0, 100_000, lo_open=True),  # 100x N_delta
    "detection.min_range_m": _NON_NEGATIVE,
    "description.voxel_sizes_m": _POSITIVE,
    "description.patch_size": _Range(0, 64, lo_open=True),  # 64^3 voxels a patch
    "description.batch_size": _Range(0, 65_536, lo_open=True),
    "description.max_voxels": _NON_NEGATIVE,  # 0: all occupied voxels
    "matching.inlier_threshold_m": _POSITIVE,
    "matching.min_iterations": _AT_LEAST_1,
    "matching.max_iterations": _Range(1, 1_000_000),  # RANSAC: 100x the paper's 10,000
    "matching.confidence": _Range(0, 1, lo_open=True, hi_open=True),
    "matching.min_inliers": _Range(3),  # a rigid fit needs 3 pairs
    "matching.refine_scale_m": _NON_NEGATIVE,  # 0: plain least squares
    "matching.refine_iterations": _Range(0, 1_000),
    "matching.seed": _NON_NEGATIVE,  # np.random.default_rng refuses negative seeds
    "matching.point_sigma_floor_m": _POSITIVE,  # a zero sigma is an infinite information
    "matching.max_step_change_m": _NON_NEGATIVE,  # 0: off
    "matching.max_step_change_deg": _NON_NEGATIVE,
    "keyframes.min_gap": _AT_LEAST_1,
    "keyframes.max_gap": _AT_LEAST_1,
    "registration.initial_threshold_m": _POSITIVE,
    "registration.decay": _Range(0, 1, lo_open=True),
    "registration.min_threshold_m": _NON_NEGATIVE,  # 0: eq. 7 without a floor
    "registration.max_iterations": _Range(1, 10_000),  # ICP: 200x the default 50
    "registration.ground_voxel_m": _POSITIVE,
    "registration.max_correction_deg": _POSITIVE,
    "registration.max_correction_m": _POSITIVE,
    "registration.min_correspondences": _AT_LEAST_1,
    "registration.point_sigma_floor_m": _POSITIVE,
    "backend.robust_k": _POSITIVE,
    "loops.rings": _Range(1, 1_000),
    "loops.sectors": _Range(4, 3_600),  # 0.1 deg
    "loops.max_range_m": _POSITIVE,
    "loops.skip_recent_s": _NON_NEGATIVE,
    "loops.prior_radius_m": _POSITIVE,
    "loops.prior_drift": _NON_NEGATIVE,
    "loops.retrieval_candidates": _Range(1, 10_000),
    "loops.verify_candidates": _Range(1, 1_000),
    "loops.max_context_distance": _Range(0, 1),
    "loops.redescribe_above_deg": _Range(0, 180),
    "loops.min_inliers": _Range(3),
    "loops.min_overlap": _Range(0, 1),
    "loops.max_rms_m": _POSITIVE,
    "loops.overlap_gate_m": _POSITIVE,
    "loops.max_distance_m": _POSITIVE,
    "loops.sigma_floor_rot_rad": _POSITIVE,
    "loops.sigma_floor_trans_m": _POSITIVE,
    "loops.satellites": _Range(0, 1_000),
    "loops.reanchor_neighbours": _NON_NEGATIVE,
    "loops.database_keypoints": _Range(1, 100_000),
    "loops.database_voxel_m": _POSITIVE,
    "loops.database_budget_bytes": _AT_LEAST_1,
    "backend.relinearize_threshold": _NON_NEGATIVE,  # 0: relinearise on every update
    "backend.prediction_sigma_rot_rad": _POSITIVE,
    "backend.prediction_sigma_trans_m": _POSITIVE,
    "backend.loop_kernel_k": _POSITIVE,  # sigmas; a zero gate switches every loop off
    "model.frame_workers": _Range(0, 256),  # 0: automatic
    "model.threads": _Range(0, 4_096),  # 0: automatic
    "synthetic.frames": _AT_LEAST_1,
    "synthetic.seed": _NON_NEGATIVE,
    "synthetic.range_noise_m": _NON_NEGATIVE,
}

#: Pairs ``(a, op, b)`` that must hold as ``a op b``.
_ORDERED: tuple[tuple[str, str, str], ...] = (
    ("matching.min_iterations", "<=", "matching.max_iterations"),
    ("keyframes.min_gap", "<=", "keyframes.max_gap"),
    ("projection.beams", "<=", "projection.rows"),
    ("projection.crop_rows", "<=", "projection.rows"),
    ("projection.crop_cols", "<=", "projection.cols"),
    ("projection.fov_down_deg", "<", "projection.fov_up_deg"),
)

_CUDA_DEVICE = re.compile(r"cuda(:[0-9]+)?")


def check_device(device: str, where: str) -> str:
    """Check a torch device name and resolve ``"auto"``; ``where`` (``--device``) prefixes errors.

    Accepts ``"cpu"``, ``"cuda"``, ``"cuda:N"`` and ``"auto"`` (``"cuda"`` when
    ``torch.cuda.is_available()``, else ``"cpu"``) and returns the concrete device. Anything
    else, or a CUDA device that torch cannot see, is a :class:`ConfigError`. torch is imported
    only for a device other than ``"cpu"``, so a CPU config stays light.
    """
    if device == "cpu":
        return device
    if not isinstance(device, str) or not (device == "auto" or _CUDA_DEVICE.fullmatch(device)):
        raise ConfigError(f"{where}: {device!r} is not a device (use cpu, cuda, cuda:N or auto)")
    import torch

    if not torch.cuda.is_available():
        if device == "auto":
            return "cpu"
        raise ConfigError(
            f"{where}: {device!r} requested but torch {torch.__version__} has no CUDA device "
            "(use cpu or auto)"
        )
    if device == "auto":
        return "cuda"
    index, count = int(device.partition(":")[2] or 0), torch.cuda.device_count()
    if index >= count:
        raise ConfigError(f"{where}: {device!r} requested but torch sees {count} CUDA device(s)")
    return device


def check_positive_int(value: Any, where: str) -> int:
    """``value`` as an int > 0 (``3``, ``"3"`` and ``3.0`` are fine); else a :class:`ConfigError`.

    For command-line sizes such as ``train --batch-size``; ``where`` names the option.
    """
    n = _to_int(value, where)
    _check_number(n, _POSITIVE, where)
    return n


def check_positive_float(value: Any, where: str) -> float:
    """``value`` as a finite float > 0; else a :class:`ConfigError`.

    For command-line values such as ``train --lr``; ``where`` names the option.
    """
    x = _to_float(value, where)
    _check_number(x, _POSITIVE, where)
    return x


def _to_bool(value: Any, where: str) -> bool:
    """true/false, 1/0, yes/no, on/off for a string; Python truth for anything else."""
    if isinstance(value, str):
        low = value.strip().lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"{where}: cannot read {value!r} as bool")
    return bool(value)


def _to_int(value: Any, where: str) -> int:
    """An integral value as int (``3``, ``"3"``, ``3.0``, ``"1e3"``); refuses ``1.7``, ``True``."""
    number = value
    if isinstance(value, str):
        try:
            return int(value.strip())
        except ValueError:
            try:
                number = float(value)
            except ValueError:
                raise ConfigError(f"{where}: cannot read {value!r} as int") from None
    if isinstance(number, numbers.Integral) and not isinstance(number, bool):
        return int(number)
    if isinstance(number, float) and number.is_integer():
        return int(number)
    raise ConfigError(f"{where}: {value!r} is not an integer")


def _to_float(value: Any, where: str) -> float:
    """A number or numeric string as float (finiteness is checked by :func:`_check_number`)."""
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, str)):
        raise ConfigError(f"{where}: {value!r} is not a number")
    try:
        return float(value)
    except ValueError:
        raise ConfigError(f"{where}: cannot read {value!r} as float") from None


def _item_hints(args: tuple[Any, ...], n: int) -> tuple[Any, ...]:
    """Item types of ``tuple[X, ...]`` (n times X) or ``tuple[X, Y, Z]`` (as given)."""
    return (args[0],) * n if args[1:] == (Ellipsis,) else args


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """Convert a YAML / --set value to the field's annotated type ``hint``."""
    if hint is bool:
        return _to_bool(value, where)
    if hint is int:
        return _to_int(value, where)
    if hint is float:
        return _to_float(value, where)
    if hint is str or get_origin(hint) is Literal:
        if isinstance(value, (dict, list)):
            raise ConfigError(f"{where}: {value!r} is not a string")
        return str(value)
    if get_origin(hint) is tuple:
        if isinstance(value, str):
            value = _yaml_value(value, where)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: {value!r} is not a list")
        items = _item_hints(get_args(hint), len(value))
        if len(items) != len(value):
            raise ConfigError(f"{where}: {list(value)!r} must have {len(items)} values")
        return tuple(_coerce(v, t, f"{where}[{i}]") for i, (v, t) in enumerate(zip(value, items)))
    return value


def _check_number(value: Any, rule: _Range | None, where: str) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{where}: {value!r} is not a number")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: {value!r} is not a finite number")
    if rule is not None and value not in rule:
        raise ConfigError(f"{where}: {value!r} must be {rule}")


def _check_value(value: Any, hint: Any, rule: _Range | None, where: str) -> None:
    """One field: a ``Literal`` option, an integer, a finite float, within ``rule`` if any."""
    if get_origin(hint) is Literal:
        allowed = get_args(hint)
        if value not in allowed:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(str, allowed))}")
    elif get_origin(hint) is tuple:
        for i, (v, t) in enumerate(zip(value, _item_hints(get_args(hint), len(value)))):
            _check_value(v, t, rule, f"{where}[{i}]")
    elif hint is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ConfigError(f"{where}: {value!r} is not an integer")
        _check_number(value, rule, where)
    elif hint is float:
        _check_number(value, rule, where)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """The resolved field annotations of a config dataclass (they are strings in the source)."""
    return get_type_hints(cls, include_extras=True)


def _leaves(obj: Any, prefix: str = "") -> dict[str, tuple[Any, Any]]:
    """``{"section.key": (value, annotation)}`` for every non-dataclass field under ``obj``."""
    out: dict[str, tuple[Any, Any]] = {}
    hints = _hints(type(obj))
    for f in fields(obj):
        value = getattr(obj, f.name)
        if is_dataclass(value):
            out.update(_leaves(value, f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = (value, hints[f.name])
    return out


def validate_config(cfg: PipelineConfig) -> PipelineConfig:
    """Check every value of ``cfg``; return it with ``model.device`` resolved (see check_device).

    ``Literal`` fields must hold one of their options, ints be ints, floats be finite, the fields
    of ``_RULES`` lie in their range and the pairs of ``_ORDERED`` be ordered. The first broken
    rule raises a one-line :class:`ConfigError` naming the key and the value.
    """
    leaves = _leaves(cfg)
    for key, (value, hint) in leaves.items():
        _check_value(value, hint, _RULES.get(key), f"config {key}")
    for a, op, b in _ORDERED:
        va, vb = leaves[a][0], leaves[b][0]
        if not (va <= vb if op == "<=" else va < vb):
            raise ConfigError(f"config {a}: {va!r} must be {op} {b} ({vb!r})")
    device = check_device(cfg.model.device, "config model.device")
    if device != cfg.model.device:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, device=device))
    return cfg


# --- Loading ----------------------------------------------------------------------------------


def _first_line(err: Exception) -> str:
    return (str(err).splitlines() or [type(err).__name__])[0]


def _yaml_value(raw: str, where: str) -> Any:
    """A ``--set`` value or a list written as a string, parsed as YAML."""
    try:
        return yaml.safe_load(raw)
    except yaml.YAMLError as err:
        raise ConfigError(f"{where}: {raw!r} is not a YAML value ({_first_line(err)})") from err
    except RecursionError:
        raise ConfigError(f"{where}: {raw[:20]!r}... is not a YAML value (nested too deeply)") from None


def _apply(obj: Any, overrides: dict[str, Any], prefix: str = "") -> Any:
    known = {f.name: f for f in fields(obj)}
    hints = _hints(type(obj))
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
            changes[key] = _coerce(value, hints[key], f"config {where}")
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
            child = node.setdefault(p, {})
            if not isinstance(child, dict):
                raise ConfigError(f"--set {item}: '{p}' was already given a value")
            node = child
        node[parts[-1]] = _yaml_value(raw, f"--set {key.strip()}") if raw.strip() else ""
    return out


def _read_yaml(path: Path) -> dict[str, Any]:
    """The mapping in a UTF-8 YAML file (a leading BOM is dropped)."""
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not a config file")
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read ({err.strerror or err})") from err
    try:
        text = raw.decode("utf-8").removeprefix("\ufeff")
    except UnicodeDecodeError as err:
        at = err.start
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{raw[at]:02x} at offset {at})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML ({_first_line(err)})") from err
    except RecursionError:
        raise ConfigError(f"{path}: not a config file (YAML nested too deeply to read)") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    return data


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> PipelineConfig:
    """Defaults, then the YAML file at ``path`` (if any), then ``--set`` overrides, validated.

    Every value is checked here (:func:`validate_config`), before any stage runs, and
    ``model.device="auto"`` is resolved; a bad key, value or file is a :class:`ConfigError`.
    """
    cfg = PipelineConfig()
    if path is not None:
        cfg = _apply(cfg, _read_yaml(Path(path)))
    return validate_config(_apply(cfg, parse_set(overrides)))


def config_to_dict(cfg: Any) -> dict[str, Any]:
    out = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = config_to_dict(v) if is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def dump_config(cfg: PipelineConfig, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
