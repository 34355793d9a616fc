"""A GTSAM factor graph over all frames: batch Levenberg-Marquardt or incremental iSAM2.

This is the only module of the package that imports gtsam; ``gtsam.Pose3`` never leaves it.

Model
-----
- One ``Pose3`` variable per frame (integer key = frame index), the pose ``T_w_k`` (4, 4).
- A prior on frame 0 (``PriorFactorPose3``), strong unless told otherwise.
- A ``BetweenFactorPose3`` per relative-pose measurement ``T_i_j`` (pose of j in i). Its noise model
  is ``noiseModel.Gaussian.Information(Lambda)`` with the edge's (6, 6) information ``Lambda`` in
  GTSAM tangent order ``[rx, ry, rz, tx, ty, tz]``, perturbation on the right (frame j's
  coordinates). Frame-to-frame RANSAC edges carry the Gauss-Newton information of their inlier
  pairs (:func:`caelo_graph.information.information_from_point_pairs`: ``sum J^T J / sigma^2`` of
  the point-to-point residuals); keyframe ICP edges carry ICP's information, which is built the same
  way from many more correspondences and is therefore much stronger.
- Optionally a robust kernel (Huber or Cauchy, threshold ``robust_k`` on the whitened error) wraps
  the noise model of the edges flagged robust (``noiseModel.Robust``).
- iSAM2 is fed frame by frame as the frames arrive (:func:`feed_isam2`): frame k with the
  odometry's step from the current estimate of frame k-1 as its initial guess, every edge ending at
  k, one update.

Defaults (kernel, relinearisation threshold) are :class:`caelo_graph.config.BackendConfig`'s.

GTSAM 4.3 accepts invalid rotations silently and can crash on bad input, so every pose and
information matrix is validated here before it reaches gtsam.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from typing import Literal

import gtsam
import numpy as np

from caelo_graph import se3
from caelo_graph.config import BackendConfig
from caelo_graph.errors import GeometryError
from caelo_graph.information import information_from_sigmas
from caelo_graph.types import Edge

logger = logging.getLogger(__name__)

RobustKernel = Literal["none", "huber", "cauchy"]
Solver = Literal["batch", "isam2"]

#: Default prior on frame 0: 1e-6 rad and 1e-6 m standard deviations (GTSAM order).
DEFAULT_PRIOR_INFORMATION = information_from_sigmas(1e-6, 1e-6)
#: Edge kinds that get the robust kernel in :func:`smooth_trajectory` / ``add_edge_obj`` by default.
ROBUST_EDGE_KINDS = frozenset({"ransac", "prediction", "loop", "custom"})


def _check_key(key: object, name: str) -> int:
    if isinstance(key, bool) or not isinstance(key, (int, np.integer)):
        raise GeometryError(f"{name}: key must be an int, got {type(key).__name__}")
    if int(key) < 0:
        raise GeometryError(f"{name}: key must be >= 0, got {key}")
    return int(key)


def _check_pose(pose: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(pose, dtype=np.float64)
    if T.shape != (4, 4):
        raise GeometryError(f"{name}: expected a (4, 4) pose, got shape {T.shape}")
    se3.check_se3(T, name=name)
    # Re-orthonormalise the tiny residue check_se3 tolerates, so gtsam sees an exact rotation.
    out = T.copy()
    out[:3, :3] = se3.project_to_so3(T[:3, :3])
    return out


def _first_line(err: Exception) -> str:
    lines = [ln for ln in str(err).strip().splitlines() if ln.strip()]
    return lines[0] if lines else type(err).__name__


def check_information(information: np.ndarray, name: str = "information") -> np.ndarray:
    """Validate a (6, 6) information matrix: finite, symmetric, positive definite.

    Returns the symmetrised float64 copy; raises :class:`GeometryError` naming the problem.
    """
    L = np.asarray(information, dtype=np.float64)
    if L.shape != (6, 6):
        raise GeometryError(f"{name}: expected shape (6, 6), got {L.shape}")
    if not np.all(np.isfinite(L)):
        raise GeometryError(f"{name}: contains NaN or infinite values")
    scale = max(1.0, float(np.max(np.abs(L))))
    if not np.allclose(L, L.T, rtol=0.0, atol=1e-9 * scale):
        raise GeometryError(f"{name}: not symmetric")
    L = 0.5 * (L + L.T)
    try:
        np.linalg.cholesky(L)
    except np.linalg.LinAlgError:
        eig = float(np.linalg.eigvalsh(L).min())
        raise GeometryError(
            f"{name}: not positive definite (smallest eigenvalue {eig:.3g})"
        ) from None
    eig = np.linalg.eigvalsh(L)
    if eig[0] <= 1e-15 * eig[-1]:
        raise GeometryError(
            f"{name}: numerically singular (eigenvalues {eig[0]:.3g} .. {eig[-1]:.3g})"
        )
    return L


class PoseGraph:
    """A pose graph of ``Pose3`` variables with priors and between-factors, solved by GTSAM.

    Keys are non-negative ints (frame indices); poses are (4, 4) float64 ``T_w_k``; information
    matrices are (6, 6) in GTSAM tangent order ``[rx, ry, rz, tx, ty, tz]`` (right perturbation).

    Args:
        robust_kernel: ``"none"``, ``"huber"`` or ``"cauchy"``, applied to edges added with
            ``robust=True``.
        robust_k: kernel threshold on the whitened error (Huber's 1.345 gives 95 % efficiency).
        solver: what :meth:`optimize` runs: batch Levenberg-Marquardt or an iSAM2 update.
            :meth:`update` is always incremental iSAM2.
        relinearize_threshold: iSAM2 relinearises a variable when its tangent update exceeds this
            (rad / m); below it the linearisation point is kept, so iSAM2 and batch agree to about
            its square times the problem's scale (1e-5 m on a 60-frame chain at the default).

    Example (the README's):

    >>> import numpy as np
    >>> from caelo_graph import se3
    >>> from caelo_graph.backend.graph import PoseGraph
    >>> from caelo_graph.information import information_from_sigmas
    >>> info = information_from_sigmas(0.01, 0.1)   # rad, m; rotation first
    >>> step = se3.make_pose(np.eye(3), [1.0, 0.0, 0.0])
    >>> graph = PoseGraph(robust_kernel="huber")
    >>> for k in range(4):  # drifted initial guesses
    ...     graph.add_pose(k, se3.make_pose(np.eye(3), [1.1 * k, 0.2 * k, 0.0]))
    >>> graph.add_prior(0, np.eye(4))
    >>> for k in range(3):  # odometry
    ...     graph.add_edge(k, k + 1, step, info)
    >>> graph.add_edge(0, 3, se3.make_pose(np.eye(3), [3.0, 0.0, 0.0]), info)  # a loop closure
    >>> poses = graph.optimize()
    >>> poses.shape
    (4, 4, 4)
    >>> bool(np.allclose(poses[3, :3, 3], [3.0, 0.0, 0.0], atol=1e-6))
    True
    >>> sigmas = np.sqrt(np.diag(graph.marginals(3)))   # [rx, ry, rz, tx, ty, tz]
    >>> bool(sigmas[0] < sigmas[3])
    True
    >>> graph.add_pose(4, se3.make_pose(np.eye(3), [4.2, 0.0, 0.0]))  # a new frame arrives
    >>> graph.add_edge(3, 4, step, info)
    >>> bool(np.allclose(graph.update()[4, :3, 3], [4.0, 0.0, 0.0], atol=1e-6))
    True
    """

    def __init__(
        self,
        robust_kernel: RobustKernel = BackendConfig.robust_kernel,
        robust_k: float = BackendConfig.robust_k,
        solver: Solver = BackendConfig.graph_solver,
        relinearize_threshold: float = BackendConfig.relinearize_threshold,
    ) -> None:
        if robust_kernel not in ("none", "huber", "cauchy"):
            raise GeometryError(
                "PoseGraph: robust_kernel must be 'none', 'huber' or 'cauchy', "
                f"got {robust_kernel!r}"
            )
        if solver not in ("batch", "isam2"):
            raise GeometryError(f"PoseGraph: solver must be 'batch' or 'isam2', got {solver!r}")
        if not np.isfinite(robust_k) or robust_k <= 0:
            raise GeometryError(f"PoseGraph: robust_k must be finite and > 0, got {robust_k}")
        self.robust_kernel: RobustKernel = robust_kernel
        self.robust_k = float(robust_k)
        self.solver: Solver = solver
        if not np.isfinite(relinearize_threshold) or relinearize_threshold < 0:
            raise GeometryError(
                "PoseGraph: relinearize_threshold must be finite and >= 0, "
                f"got {relinearize_threshold}"
            )
        self.relinearize_threshold = float(relinearize_threshold)

        self._initial: dict[int, np.ndarray] = {}
        self._estimate: dict[int, np.ndarray] = {}
        self._graph = gtsam.NonlinearFactorGraph()  # every factor, for batch and marginals
        self._parent: dict[int, int] = {}  # union-find over factor connectivity
        self._unanchored: set[int] = set()  # keys not yet known to reach a prior
        self._prior_keys: set[int] = set()
        # iSAM2 state: factors and values not yet pushed.
        self._isam: gtsam.ISAM2 | None = None
        self._pending_factors = gtsam.NonlinearFactorGraph()
        self._pending_keys: list[int] = []

    # ------------------------------------------------------------------ building
    @property
    def keys(self) -> list[int]:
        """Sorted pose keys."""
        return sorted(self._initial)

    def __len__(self) -> int:
        return len(self._initial)

    def add_pose(self, key: int, initial: np.ndarray) -> None:
        """Add variable ``key`` with initial guess ``initial`` (4, 4) float64 ``T_w_key``."""
        k = _check_key(key, "add_pose")
        if k in self._initial:
            raise GeometryError(f"add_pose: key {k} already exists")
        T = _check_pose(initial, f"add_pose: initial pose of key {k}")
        self._initial[k] = T
        self._pending_keys.append(k)
        self._parent[k] = k
        self._unanchored.add(k)

    def _require(self, key: int, name: str) -> int:
        k = _check_key(key, name)
        if k not in self._initial:
            raise GeometryError(f"{name}: unknown key {k} (add_pose it first)")
        return k

    def _noise(self, information: np.ndarray, robust: bool) -> gtsam.noiseModel.Base:
        base = gtsam.noiseModel.Gaussian.Information(information)
        if not robust or self.robust_kernel == "none":
            return base
        if self.robust_kernel == "huber":
            m = gtsam.noiseModel.mEstimator.Huber.Create(self.robust_k)
        else:
            m = gtsam.noiseModel.mEstimator.Cauchy.Create(self.robust_k)
        return gtsam.noiseModel.Robust.Create(m, base)

    def _add_factor(self, factor: gtsam.NonlinearFactor, keys: tuple[int, ...]) -> None:
        self._graph.add(factor)
        self._pending_factors.add(factor)
        for other in keys[1:]:
            ra, rb = self._find(keys[0]), self._find(other)
            if ra != rb:
                self._parent[ra] = rb

    def add_prior(self, key: int, pose: np.ndarray, information: np.ndarray | None = None) -> None:
        """Prior ``pose`` (4, 4) on ``key``; ``information`` (6, 6), GTSAM order, default strong."""
        k = self._require(key, "add_prior")
        T = _check_pose(pose, f"add_prior: pose of key {k}")
        L = check_information(
            DEFAULT_PRIOR_INFORMATION if information is None else information,
            f"add_prior: information of key {k}",
        )
        factor = gtsam.PriorFactorPose3(k, gtsam.Pose3(T), gtsam.noiseModel.Gaussian.Information(L))
        self._add_factor(factor, (k,))
        self._prior_keys.add(k)

    def add_edge(
        self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray, robust: bool = True
    ) -> None:
        """Between-factor: pose of frame j in frame i, ``T_i_j`` (4, 4), with (6, 6) information.

        ``robust``: wrap the noise model in the graph's robust kernel (no effect when it is "none").
        """
        if i == j:
            raise GeometryError(f"add_edge: an edge needs two different keys, got {i} and {j}")
        unknown = [int(k) for k in (i, j) if _check_key(k, "add_edge") not in self._initial]
        if unknown:
            raise GeometryError(f"add_edge: edge {i} -> {j} refers to unknown key(s) {unknown}")
        T = _check_pose(T_i_j, f"add_edge: T_i_j of edge {i} -> {j}")
        L = check_information(information, f"add_edge: information of edge {i} -> {j}")
        factor = gtsam.BetweenFactorPose3(int(i), int(j), gtsam.Pose3(T), self._noise(L, robust))
        self._add_factor(factor, (int(i), int(j)))

    def add_edge_obj(self, edge: Edge, robust: bool | None = None) -> None:
        """Add a :class:`caelo_graph.types.Edge`; ``robust=None``: robust unless kind is "icp"."""
        if robust is None:
            robust = edge.kind in ROBUST_EDGE_KINDS
        self.add_edge(edge.i, edge.j, edge.T_i_j, edge.information, robust=robust)

    # ------------------------------------------------------------------ solving
    def _find(self, a: int) -> int:
        parent = self._parent
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    def _check_anchored(self) -> None:
        """Every key must reach a prior through factors (else the system is indeterminate)."""
        if not self._unanchored:
            return
        anchored = {self._find(k) for k in self._prior_keys}
        self._unanchored = {k for k in self._unanchored if self._find(k) not in anchored}
        if self._unanchored:
            loose = sorted(self._unanchored)
            shown = loose[:10]
            more = "" if len(loose) <= 10 else f" and {len(loose) - 10} more"
            raise GeometryError(
                f"PoseGraph: key(s) {shown}{more} are not connected to any prior; "
                "add a prior or edges"
            )

    def _stack(self) -> np.ndarray:
        keys = self.keys
        if not keys:
            return np.zeros((0, 4, 4))
        return np.stack([self._estimate.get(k, self._initial[k]) for k in keys])

    def _store(self, values: gtsam.Values) -> None:
        for k in self._initial:
            if values.exists(k):
                self._estimate[k] = values.atPose3(k).matrix()

    def optimize(self, max_iterations: int = 100, relative_error_tol: float = 1e-6) -> np.ndarray:
        """Solve the whole graph; returns (N, 4, 4) float64 ``T_w_k`` in key order.

        ``solver="batch"``: Levenberg-Marquardt from the initial guesses given to :meth:`add_pose`,
        until the relative decrease of the error falls below ``relative_error_tol`` (robust kernels
        converge slowly: Huber on a 4,541-pose chain needs ~40 iterations at 1e-6, 100+ at 1e-10).
        ``solver="isam2"``: push everything pending to iSAM2 and iterate its update until the
        estimate settles (at most ``max_iterations`` extra updates).
        """
        if not self._initial:
            raise GeometryError("PoseGraph.optimize: the graph has no poses")
        self._check_anchored()
        if self.solver == "isam2":
            return self._isam_optimize(max_iterations)
        values = gtsam.Values()
        for k, T in self._initial.items():
            values.insert(k, gtsam.Pose3(T))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(max_iterations))
        params.setRelativeErrorTol(float(relative_error_tol))
        params.setAbsoluteErrorTol(0.0)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(self._graph, values, params).optimize()
        except RuntimeError as err:  # indeterminate system and the like
            raise GeometryError(f"PoseGraph.optimize: GTSAM failed: {_first_line(err)}") from None
        self._store(result)
        logger.debug(
            "batch LM: %d poses, %d factors, error %.6g",
            len(self._initial),
            self._graph.size(),
            self._graph.error(result),
        )
        return self._stack()

    def update(self) -> np.ndarray:
        """Incremental iSAM2: push the factors and poses added since the last update.

        Returns the current estimate of every pose, (N, 4, 4) float64 in key order (O(N); use
        :meth:`push` and :meth:`estimate` in a per-frame loop).
        """
        self.push()
        return self._isam_full_estimate()

    def push(self) -> None:
        """One iSAM2 update with the factors and poses added since the last push; no estimate."""
        if not self._initial:
            raise GeometryError("PoseGraph.update: the graph has no poses")
        self._check_anchored()
        if self._isam is None:
            params = gtsam.ISAM2Params()
            params.setRelinearizeThreshold(self.relinearize_threshold)
            params.relinearizeSkip = 1
            self._isam = gtsam.ISAM2(params)
        values = gtsam.Values()
        for k in self._pending_keys:
            values.insert(k, gtsam.Pose3(self._estimate.get(k, self._initial[k])))
        try:
            self._isam.update(self._pending_factors, values)
        except RuntimeError as err:
            raise GeometryError(f"PoseGraph.update: GTSAM failed: {_first_line(err)}") from None
        self._pending_factors = gtsam.NonlinearFactorGraph()
        self._pending_keys = []

    def estimate(self, key: int) -> np.ndarray:
        """(4, 4) float64 current estimate of one pose: iSAM2's if pushed, else the latest solve's
        or the initial guess."""
        k = self._require(key, "estimate")
        if self._isam is not None and k not in self._pending_keys:
            return self._isam.calculateEstimatePose3(k).matrix()
        return self._estimate.get(k, self._initial[k]).copy()

    def _isam_full_estimate(self) -> np.ndarray:
        assert self._isam is not None
        self._store(self._isam.calculateEstimate())
        return self._stack()

    def _isam_optimize(self, max_iterations: int) -> np.ndarray:
        """Push, then repeat iSAM2 updates (relinearisation) until the estimate settles."""
        self.push()
        assert self._isam is not None
        previous = self._isam.calculateEstimate()
        try:
            for _ in range(max_iterations):
                self._isam.update()
                current = self._isam.calculateEstimate()
                change = max(
                    float(np.linalg.norm(previous.atPose3(k).localCoordinates(current.atPose3(k))))
                    for k in self._initial
                )
                previous = current
                if change < 1e-10:
                    break
        except RuntimeError as err:
            raise GeometryError(f"PoseGraph.optimize: GTSAM failed: {_first_line(err)}") from None
        self._store(previous)
        return self._stack()

    def marginals(self, key: int) -> np.ndarray:
        """(6, 6) float64 marginal covariance of ``key`` at the latest estimate.

        Tangent order is GTSAM's ``[rx, ry, rz, tx, ty, tz]`` (rad, m), right perturbation (the
        pose's own frame). Before any solve the estimate is the initial guesses.
        """
        k = self._require(key, "marginals")
        self._check_anchored()
        values = gtsam.Values()
        for kk in self._initial:
            values.insert(kk, gtsam.Pose3(self._estimate.get(kk, self._initial[kk])))
        try:
            return np.asarray(gtsam.Marginals(self._graph, values).marginalCovariance(k))
        except RuntimeError as err:
            raise GeometryError(f"PoseGraph.marginals: GTSAM failed: {_first_line(err)}") from None


def smooth_trajectory(
    initial_poses: np.ndarray,
    edges: Sequence[Edge],
    solver: Solver = BackendConfig.graph_solver,
    robust_kernel: RobustKernel = BackendConfig.robust_kernel,
    robust_k: float = BackendConfig.robust_k,
    prior_information: np.ndarray | None = None,
    relinearize_threshold: float = BackendConfig.relinearize_threshold,
) -> np.ndarray:
    """Smooth a whole trajectory with the factor graph (issue 5, deliverable 2).

    Args:
        initial_poses: (N, 4, 4) float64 ``T_w_k`` of every frame (the odometry), initial guesses.
            Frame 0's initial pose is also its prior.
        edges: relative-pose measurements between frames in [0, N): frame-to-frame RANSAC edges
            (robust kernel applied), keyframe ICP edges (``kind="icp"``, no kernel) and any other
            kind (robust). Each edge's ``information`` is used as is.
        solver: ``"batch"`` (Levenberg-Marquardt over everything) or ``"isam2"`` (frames fed one by
            one as they arrive, :func:`feed_isam2`, then iSAM2 updates until it settles).
        robust_kernel, robust_k: see :class:`PoseGraph` (default: the pipeline's, no kernel).
        prior_information: (6, 6) information of the prior on frame 0; default very strong.
        relinearize_threshold: iSAM2's, see :class:`PoseGraph`.

    Returns:
        (N, 4, 4) float64 smoothed poses ``T_w_k``.
    """
    T = np.asarray(initial_poses, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise GeometryError(f"smooth_trajectory: initial_poses must be (N, 4, 4), got {T.shape}")
    N = len(T)
    for e in edges:
        bad = [k for k in (e.i, e.j) if not 0 <= int(k) < N]
        if bad:
            raise GeometryError(
                f"smooth_trajectory: edge {e.i} -> {e.j} refers to unknown frame(s) {bad} (N={N})"
            )
    graph = PoseGraph(
        robust_kernel=robust_kernel,
        robust_k=robust_k,
        solver=solver,
        relinearize_threshold=relinearize_threshold,
    )
    if solver == "batch":
        for k in range(N):
            graph.add_pose(k, T[k])
        graph.add_prior(0, T[0], prior_information)
        for e in edges:
            graph.add_edge_obj(e)
        return graph.optimize()

    for _ in feed_isam2(graph, T, edges, prior_information):
        pass
    return graph.optimize()


def feed_isam2(
    graph: PoseGraph,
    initial_poses: np.ndarray,
    edges: Sequence[Edge],
    prior_information: np.ndarray | None = None,
) -> Iterator[int]:
    """Feed an empty graph frame by frame, as an online odometry would; yields each frame index.

    Frame 0 gets its initial pose and a prior there (``prior_information``, default strong);
    frame k > 0 gets ``estimate(k - 1) @ relative(initial_poses[k - 1], initial_poses[k])`` (the
    odometry's step from the current estimate) as its initial guess. Then every edge whose later
    frame is k joins (:meth:`PoseGraph.add_edge_obj`: robust by kind) and one iSAM2 update runs
    (:meth:`PoseGraph.push`); the generator yields k after that update, so the caller can read
    :meth:`PoseGraph.estimate` or time the frame. Nothing more is solved after the last frame.

    Args:
        graph: a :class:`PoseGraph` without poses.
        initial_poses: (N, 4, 4) float64 odometry ``T_w_k``.
        edges: measurements between frames in [0, N).
        prior_information: (6, 6) information of the prior on frame 0.
    """
    T = np.asarray(initial_poses, dtype=np.float64)
    by_last: dict[int, list[Edge]] = {}
    for e in edges:
        by_last.setdefault(max(int(e.i), int(e.j)), []).append(e)
    for k in range(len(T)):
        if k == 0:
            graph.add_pose(0, T[0])
            graph.add_prior(0, T[0], prior_information)
        else:
            graph.add_pose(k, graph.estimate(k - 1) @ se3.relative(T[k - 1], T[k]))
        for e in by_last.get(k, []):
            graph.add_edge_obj(e)
        graph.push()
        yield k
