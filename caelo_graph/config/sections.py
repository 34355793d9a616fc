"""The config sections: one frozen dataclass per stage, nested in :class:`PipelineConfig`.

Defaults live here, and each field's rule beside it, in its type: ``PositiveFloat``, ``Count``,
``Annotated[int, Range(0, 1024, lo_open=True)]``, ``Ordered("<=", "rows")`` (see
:mod:`caelo_graph.config.rules`). The upper bounds of sizes and counts lie far beyond what any
sensor or run needs, and keep a typo (``cols=10000000``, ``max_iterations=1000000000``) from
allocating gigabytes or running for hours. Each stage receives only its own section.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

from caelo_graph.config.rules import (
    Count,
    Fraction,
    NonNegativeFloat,
    NonNegativeInt,
    Ordered,
    PositiveFloat,
    PositiveInt,
    Range,
)
from caelo_graph.config.train import TrainConfig


@dataclass(frozen=True)
class DataConfig:
    """Where scans come from.

    kitti_root: KITTI odometry root (``sequences/``, ``poses/``); empty means the bundled sample,
        or ``$CAELO_KITTI_ROOT`` when set.
    vertical_correction_deg: KITTI's intrinsic-calibration fix of section 4 of the paper: each point
        is rotated about the axis perpendicular to its azimuth by this angle (the paper: 0.22 deg).
        Default 0.22, as the paper and KISS-ICP do for KITTI; set 0 for other data.
    deskew: motion compensation of each scan (:mod:`caelo_graph.frontend.deskew`): ``on``, ``off``, or
        ``auto``: on where the points carry time (a time field, or the azimuth of a spinning ring)
        and the input is not motion-compensated already (KITTI's odometry scans are).
    """

    kitti_root: str = ""
    vertical_correction_deg: float = 0.22
    deskew: Literal["auto", "on", "off"] = "auto"


@dataclass(frozen=True)
class ProjectionConfig:
    """Spherical ring of the HDL-64E (eq. 1-2): 64 beams + 5 safety rows, 0.2 deg azimuth.

    max_range_m: points farther than this from the sensor (metres) are no LiDAR returns and are
        dropped by every stage (``projection.in_range``); 1 km is far beyond any spinning LiDAR.
    """

    rows: Annotated[int, Range(0, 1024, lo_open=True)] = 69  # far beyond any sensor (128 beams)
    cols: Annotated[int, Range(0, 16_384, lo_open=True)] = 1800  # 0.022 deg; the finest spinning LiDAR ~0.08
    fov_up_deg: float = 2.0
    fov_down_deg: Annotated[float, Ordered("<", "fov_up_deg")] = -24.8
    beams: Annotated[int, Range(2), Ordered("<=", "rows")] = 64  # the row height divides by beams - 1
    crop_rows: Annotated[PositiveInt, Ordered("<=", "rows")] = 64
    crop_cols: Annotated[PositiveInt, Ordered("<=", "cols")] = 1792
    max_range_m: PositiveFloat = 1000.0


@dataclass(frozen=True)
class DetectionConfig:
    """Interest points (eq. 3-5) and EIPs (section 4.3)."""

    window_half: Count = 1          # h: the (2h+1)^2 neighbourhood of eq. 4
    min_valid_neighbours: int = 5
    border: NonNegativeInt = 8
    score_threshold: float = 0.2  # delta
    max_keypoints: Annotated[int, Range(0, 100_000, lo_open=True)] = 1024  # N_delta (bound: 100x)
    min_range_m: NonNegativeFloat = 10.0  # sigma
    eip_half: NonNegativeInt = 7  # h_E


@dataclass(frozen=True)
class DescriptionConfig:
    """Multi-resolution occupancy voxel patches (section 3.3) and the 3D CAE encoder."""

    voxel_sizes_m: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (0.02, 0.16, 0.64)
    patch_size: Annotated[int, Range(0, 64, lo_open=True)] = 16  # 64^3 voxels a patch at most
    # Patches per 3D CAE forward pass. A batch's dense buffers take ~64 KB a patch (layer 3's
    # input and output, 8 and 16 channels x 8^3 floats, and its channels-last copy): ~16 MB per
    # front end at 256 against ~64 MB at 1024, two front ends at once; same codes either way.
    batch_size: Annotated[int, Range(0, 65_536, lo_open=True)] = 256
    # "auto": bfloat16 for the encoder's dense layers where the hardware computes it natively
    # (x86 AVX512-BF16 / AMX, or a CUDA GPU with bf16), else float32. Table 3 and ATE measured
    # the same either way (README); "float32" gives the exact codes; "int8" (opt-in, CPU only):
    # layers 3-6 in int8 (caelo_graph/models/quantized.py), ~1 % of the codes' range off float32.
    dtype: Literal["auto", "float32", "bfloat16", "int8"] = "auto"
    patch_layout: Literal["centred", "wrapped"] = "centred"  # "wrapped": the authors' code layout
    max_voxels: NonNegativeInt = 0  # 0: all occupied voxels; the authors kept the 496 nearest


@dataclass(frozen=True)
class MatchingConfig:
    """Descriptor matching and RANSAC (section 4.2).

    point_sigma_floor_m: floor (metres) of the per-coordinate point sigma behind a RANSAC edge's
        information (the RMS of its inlier residuals): a handful of lucky inliers never claims
        centimetre accuracy (the HDL-64E's range noise is ~2 cm; see matching.match_frames).
    max_step_change_m, max_step_change_deg: the motion gate (pipeline): a RANSAC step this far off
        the constant-velocity prediction is refused, per ``step_change_period_s`` of the scans'
        stamps (0.3 m / 2 deg per 0.1 s: 3 m/s and 20 deg/s of change in velocity; a 2 Hz input's
        gate is 1.5 m / 10 deg a frame); ``step_change_period_s`` 0: the gate per frame.
    """

    mutual: bool = False
    inlier_threshold_m: PositiveFloat = 1.0
    min_iterations: Annotated[Count, Ordered("<=", "max_iterations")] = 100
    max_iterations: Annotated[int, Range(1, 1_000_000)] = 10000  # bound: 100x the paper's 10,000
    confidence: Annotated[float, Range(0, 1, lo_open=True, hi_open=True)] = 0.999
    min_inliers: Annotated[int, Range(3)] = 8  # a rigid fit needs 3 pairs
    refine_scale_m: NonNegativeFloat = 0.15  # Cauchy IRLS refit on the inliers; 0: plain least squares
    refine_iterations: Annotated[int, Range(0, 1_000)] = 10
    seed: NonNegativeInt = 0  # np.random.default_rng refuses negative seeds
    point_sigma_floor_m: PositiveFloat = 0.05  # a zero sigma is an infinite information
    max_step_change_m: NonNegativeFloat = 0.3  # refuse a RANSAC step this far off the prediction (0: off; pipeline)
    max_step_change_deg: NonNegativeFloat = 2.0
    step_change_period_s: NonNegativeFloat = 0.1  # the max_step_change_* gate per this much of the stamps


@dataclass(frozen=True)
class KeyframeConfig:
    """Keyframes by matching-pair transfer (eq. 6)."""

    max_gap: Count = 20
    min_gap: Annotated[Count, Ordered("<=", "max_gap")] = 1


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
    initial_threshold_m: PositiveFloat = 1.0
    decay: Annotated[float, Range(0, 1, lo_open=True)] = 0.9
    min_threshold_m: NonNegativeFloat = 0.1  # floor of the eq. 7 schedule (see registration.threshold_schedule)
    max_iterations: Annotated[int, Range(1, 10_000)] = 50  # bound: 200x the default
    use_ground_planes: bool = True
    ground_voxel_m: PositiveFloat = 0.5
    max_correction_deg: PositiveFloat = 10.0
    max_correction_m: PositiveFloat = 5.0
    metric: Literal["plane", "point"] = "plane"  # the paper: point-to-point; plane measured ~4x better
    min_correspondences: Count = 30
    ground_z_max_m: float = -1.2
    point_sigma_floor_m: PositiveFloat = 0.02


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
    robust_k: PositiveFloat = 1.345
    relinearize_threshold: NonNegativeFloat = 0.01  # 0: relinearise on every update
    prediction_sigma_rot_rad: PositiveFloat = 0.05
    prediction_sigma_trans_m: PositiveFloat = 1.0
    loop_kernel: Literal["none", "huber", "cauchy", "geman_mcclure", "dcs"] = "dcs"
    loop_kernel_k: PositiveFloat = 30.0  # a zero gate would switch every loop off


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
    cae3d: str = "cae3d_distilled.pt"  # the Table 2 encoder: cae3d.pt
    device: str = "cpu"
    # Frames whose front end (detection + description) runs at once, each in its own thread
    # (Odometry.register_frames); 0: 2 on a CPU with >= 2 cores, else 1.
    frame_workers: Annotated[int, Range(0, 256)] = 0
    threads: Annotated[int, Range(0, 4_096)] = 0  # torch threads during a run; 0: the CPU count / frame_workers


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
    rings: Annotated[int, Range(1, 1_000)] = 20
    sectors: Annotated[int, Range(4, 3_600)] = 60  # 3600: 0.1 deg
    max_range_m: PositiveFloat = 80.0
    sensor_height_m: float = 1.73
    skip_recent_s: NonNegativeFloat = 30.0
    prior_radius_m: PositiveFloat = 15.0
    prior_drift: NonNegativeFloat = 0.1
    retrieval_candidates: Annotated[int, Range(1, 10_000)] = 10
    verify_candidates: Annotated[int, Range(1, 1_000)] = 2
    max_context_distance: Fraction = 0.55
    redescribe_above_deg: Annotated[float, Range(0, 180)] = 30.0
    second_yaw: bool = True
    min_inliers: Annotated[int, Range(3)] = 30
    min_overlap: Fraction = 0.35
    max_rms_m: PositiveFloat = 0.3
    overlap_gate_m: PositiveFloat = 0.5
    max_distance_m: PositiveFloat = 4.5
    sigma_floor_rot_rad: PositiveFloat = 0.001
    sigma_floor_trans_m: PositiveFloat = 0.01
    reanchor: bool = True
    reanchor_neighbours: NonNegativeInt = 1
    track: bool = True
    satellites: Annotated[int, Range(0, 1_000)] = 1
    database_keypoints: Annotated[int, Range(1, 100_000)] = 448
    database_voxel_m: PositiveFloat = 0.5
    database_budget_bytes: Count = 100_000


@dataclass(frozen=True)
class SyntheticConfig:
    """The simulated HDL-64E drive (``--seq synthetic``, ``caelo-graph synth``).

    route: the drive's shape (see :mod:`caelo_graph.sim.synthetic`): ``open`` (a street network that
        never comes back), ``loop`` (a closed circuit of >= 300 m, driven round and round) or
        ``reverse`` (out along a street, a turnaround, back on the opposite lane, and so on).
    start_m: where along the route the drive starts (metres; a ``loop`` or ``reverse`` route).
    direction: ``forward``, or ``backward`` (the route driven the other way; not ``route: reverse``).
    drive_seed: the sensor noise's seed; -1: ``seed``. The scene is ``seed``'s either way.
    sweep_s: the time a scan takes (s): 0 captures each scan in one instant; 0.1 takes each point
        at its own time of a 10 Hz turn while the car moves (a motion-distorted scan).
    speed_mps: the mean speed (m/s); 0: the route's own speed profile (3-12 m/s).
    """

    frames: Count = 100
    seed: NonNegativeInt = 0
    range_noise_m: NonNegativeFloat = 0.01
    route: Literal["open", "loop", "reverse"] = "open"
    start_m: NonNegativeFloat = 0.0
    direction: Literal["forward", "backward"] = "forward"
    drive_seed: Annotated[int, Range(-1)] = -1
    sweep_s: Annotated[float, Range(0.0, 1.0)] = 0.0
    speed_mps: Annotated[float, Range(0.0, 60.0)] = 0.0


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
    train: TrainConfig = field(default_factory=TrainConfig)
