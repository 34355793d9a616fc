"""A GTSAM pose graph (:class:`PoseGraph`): batch Levenberg-Marquardt or incremental iSAM2.

This is the only module of the package that imports gtsam; ``gtsam.Pose3`` never leaves it.

- One ``Pose3`` variable per frame (integer key = frame index), the pose ``T_w_k`` (4, 4), and a
  prior on the first (``PriorFactorPose3``), strong unless told otherwise.
- A ``BetweenFactorPose3`` per relative-pose measurement ``T_i_j`` (pose of j in i), with
  ``noiseModel.Gaussian.Information(Lambda)``: the edge's (6, 6) information in GTSAM tangent
  order ``[rx, ry, rz, tx, ty, tz]``, perturbation on the right (frame j's coordinates).
- Optionally a robust kernel (Huber or Cauchy, threshold ``robust_k`` on the whitened error) on
  the edges flagged robust (``noiseModel.Robust``).
- Loop closures (:meth:`PoseGraph.add_loop`, or edges of kind ``"loop"``) get their own kernel
  (``loop_kernel``, default DCS: a loop within ``loop_kernel_k`` sigmas counts in full, a wrong one
  far beyond it is switched off); :meth:`PoseGraph.loop_weights` says which were.
  :meth:`PoseGraph.write_g2o` writes the graph in g2o's format.

The whole-trajectory back end over this graph is :func:`caelo_graph.backend.trajectory.smooth_trajectory`.
Defaults (kernels, relinearisation threshold) are :class:`caelo_graph.config.BackendConfig`'s. The
model, the choice of DCS and its measured behaviour: docs/design/graph.md.

GTSAM 4.3 accepts invalid rotations silently and can crash on bad input, so every pose and
information matrix is validated here before it reaches gtsam.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Literal, NamedTuple, get_args

import gtsam
import numpy as np

from caelo_graph import se3
from caelo_graph.config import BackendConfig
from caelo_graph.errors import GeometryError, OutputError
from caelo_graph.frontend.information import information_from_sigmas
from caelo_graph.io.files import atomic_path
from caelo_graph.types import Edge

logger = logging.getLogger(__name__)

RobustKernel = Literal["none", "huber", "cauchy"]
LoopKernel = Literal["none", "huber", "cauchy", "geman_mcclure", "dcs"]
Solver = Literal["batch", "isam2"]
_LOOP_KERNELS: tuple[str, ...] = get_args(LoopKernel)

#: Default prior on frame 0: 1e-6 rad and 1e-6 m standard deviations (GTSAM order).
DEFAULT_PRIOR_INFORMATION = information_from_sigmas(1e-6, 1e-6)
#: Edge kinds that get the robust kernel in :meth:`PoseGraph.add_edge_obj` by default.
#: Edges of kind "loop" are loop factors (:meth:`PoseGraph.add_loop`) with the loop kernel instead.
ROBUST_EDGE_KINDS = frozenset({"ransac", "prediction", "custom"})


class LoopFactor(NamedTuple):
    """A loop closure in a :class:`PoseGraph`, as added by :meth:`PoseGraph.add_loop`.

    i, j: frame keys; T_i_j: (4, 4) float64, pose of frame j in frame i; information: (6, 6)
    float64, GTSAM tangent order ``[rx, ry, rz, tx, ty, tz]``; robust: whether the loop kernel
    wraps it.
    """

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray
    robust: bool


def _m_estimator(kernel: str, k: float) -> gtsam.noiseModel.mEstimator.Base | None:
    """GTSAM m-estimator of ``kernel`` with threshold ``k`` on the whitened error; None for "none".

    DCS's GTSAM parameter is ``Phi`` in squared whitened units (weight 1 while ``e^2 <= Phi``), so
    it gets ``k^2``: every kernel here then trusts a residual of ``k`` sigmas.
    """
    m = gtsam.noiseModel.mEstimator
    if kernel == "huber":
        return m.Huber.Create(k)
    if kernel == "cauchy":
        return m.Cauchy.Create(k)
    if kernel == "geman_mcclure":
        return m.GemanMcClure.Create(k)
    if kernel == "dcs":
        return m.DCS.Create(k * k)
    return None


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
        loop_kernel: the kernel of the loop factors (:meth:`add_loop`): ``"dcs"`` (default, see the
            module's "why DCS"), ``"geman_mcclure"``, ``"cauchy"``, ``"huber"`` or ``"none"``.
        loop_kernel_k: its threshold on the loop's whitened error (sigmas of the loop's
            information; DCS: a loop within it counts in full).

    Example (the README's):

    >>> import numpy as np
    >>> from caelo_graph import se3
    >>> from caelo_graph.backend.graph import PoseGraph
    >>> from caelo_graph.frontend.information import information_from_sigmas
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
        loop_kernel: LoopKernel = BackendConfig.loop_kernel,
        loop_kernel_k: float = BackendConfig.loop_kernel_k,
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
        if loop_kernel not in _LOOP_KERNELS:
            raise GeometryError(
                f"PoseGraph: loop_kernel must be one of {', '.join(_LOOP_KERNELS)}, "
                f"got {loop_kernel!r}"
            )
        if not np.isfinite(loop_kernel_k) or loop_kernel_k <= 0:
            raise GeometryError(
                f"PoseGraph: loop_kernel_k must be finite and > 0, got {loop_kernel_k}"
            )
        self.loop_kernel: LoopKernel = loop_kernel
        self.loop_kernel_k = float(loop_kernel_k)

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
        # Every between-factor with its plain Gaussian noise model, for write_g2o (g2o has no
        # kernels and gtsam.writeG2o refuses a Robust noise model).
        self._plain_between = gtsam.NonlinearFactorGraph()
        self._loops: list[LoopFactor] = []
        self._loop_factors: list[gtsam.BetweenFactorPose3] = []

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

    def _noise(
        self, information: np.ndarray, robust: bool, kernel: str | None = None, k: float = 0.0
    ) -> gtsam.noiseModel.Base:
        """Gaussian noise model of ``information``, wrapped in ``kernel`` (default: the graph's
        ``robust_kernel``, ``robust_k``) when ``robust``."""
        base = gtsam.noiseModel.Gaussian.Information(information)
        if kernel is None:
            kernel, k = self.robust_kernel, self.robust_k
        m = _m_estimator(kernel, k) if robust else None
        return base if m is None else gtsam.noiseModel.Robust.Create(m, base)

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

    def _checked_between(
        self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray, name: str, what: str
    ) -> tuple[int, int, np.ndarray, np.ndarray]:
        """Validate a between-factor's keys, pose and information; nothing is added on error."""
        if i == j:
            article = "an" if what[0] in "aeiou" else "a"
            raise GeometryError(
                f"{name}: {article} {what} needs two different keys, got {i} and {j}"
            )
        unknown = [int(k) for k in (i, j) if _check_key(k, name) not in self._initial]
        if unknown:
            raise GeometryError(f"{name}: {what} {i} -> {j} refers to unknown key(s) {unknown}")
        T = _check_pose(T_i_j, f"{name}: T_i_j of {what} {i} -> {j}")
        L = check_information(information, f"{name}: information of {what} {i} -> {j}")
        return int(i), int(j), T, L

    def _add_between(
        self, i: int, j: int, T: np.ndarray, L: np.ndarray, noise: gtsam.noiseModel.Base
    ) -> gtsam.BetweenFactorPose3:
        factor = gtsam.BetweenFactorPose3(i, j, gtsam.Pose3(T), noise)
        self._add_factor(factor, (i, j))
        plain = gtsam.noiseModel.Gaussian.Information(L)
        self._plain_between.add(gtsam.BetweenFactorPose3(i, j, gtsam.Pose3(T), plain))
        return factor

    def add_edge(
        self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray, robust: bool = True
    ) -> None:
        """Between-factor: pose of frame j in frame i, ``T_i_j`` (4, 4), with (6, 6) information.

        ``robust``: wrap the noise model in the graph's robust kernel (no effect when it is "none").
        """
        i, j, T, L = self._checked_between(i, j, T_i_j, information, "add_edge", "edge")
        self._add_between(i, j, T, L, self._noise(L, robust))

    def add_loop(
        self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray, robust: bool = True
    ) -> int:
        """Loop closure: pose of frame j in frame i, ``T_i_j`` (4, 4), with (6, 6) information.

        A between-factor like :meth:`add_edge`'s, wrapped in the graph's *loop* kernel
        (``loop_kernel``, ``loop_kernel_k``) when ``robust``, so that a wrong loop is switched off
        rather than followed; ``robust=False``: plain least squares (a loop known to be right).
        ``information`` is the verification's (RANSAC / ICP), in GTSAM order, as for the other
        edges. Both keys must exist; in an online graph the loop joins with the later frame.
        Returns the loop's index in :attr:`loops`, :meth:`loop_residuals` and :meth:`loop_weights`.
        """
        i, j, T, L = self._checked_between(i, j, T_i_j, information, "add_loop", "loop")
        noise = self._noise(L, robust, self.loop_kernel, self.loop_kernel_k)
        self._loop_factors.append(self._add_between(i, j, T, L, noise))
        self._loops.append(LoopFactor(i, j, T, L, bool(robust)))
        return len(self._loops) - 1

    @property
    def loops(self) -> list[LoopFactor]:
        """The loop factors added so far, in order: ``(i, j, T_i_j, information, robust)``."""
        return list(self._loops)

    def add_edge_obj(self, edge: Edge, robust: bool | None = None) -> None:
        """Add a :class:`caelo_graph.types.Edge`; ``robust=None``: robust unless kind is "icp".

        An edge of kind "loop" becomes a loop factor (:meth:`add_loop`, the loop kernel).
        """
        if edge.kind == "loop":
            self.add_loop(edge.i, edge.j, edge.T_i_j, edge.information, robust=robust is not False)
            return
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

    def _latest_values(self) -> gtsam.Values:
        """Values of the latest estimate (last :meth:`optimize` / :meth:`update`, else initial)."""
        values = gtsam.Values()
        for k in self._initial:
            values.insert(k, gtsam.Pose3(self._estimate.get(k, self._initial[k])))
        return values

    def loop_residuals(self) -> np.ndarray:
        """(L,) float64 whitened error of each loop at the latest estimate, in :attr:`loops` order.

        ``sqrt(r^T Lambda r)`` with ``r`` the between-factor's error (GTSAM order, rad and m) and
        ``Lambda`` the loop's information: the loop's disagreement with the map in its own sigmas,
        the quantity the loop kernel acts on. Latest estimate: the last :meth:`optimize` or
        :meth:`update` (:meth:`push` alone stores none), else the initial guesses.
        """
        if not self._loops:
            return np.zeros(0)
        values = self._latest_values()
        out = np.empty(len(self._loops))
        for n, (loop, factor) in enumerate(zip(self._loops, self._loop_factors)):
            r = np.asarray(factor.unwhitenedError(values), dtype=np.float64)
            out[n] = np.sqrt(max(float(r @ loop.information @ r), 0.0))
        return out

    def loop_weights(self) -> np.ndarray:
        """(L,) float64 in [0, 1]: the loop kernel's weight of each loop at the latest estimate.

        The factor by which the kernel scales the loop's information at its current residual
        (:meth:`loop_residuals`): 1 counts in full; near 0 the kernel has switched the loop off
        (for DCS the weight is ``s^2``, ``s`` the switch value of switchable constraints). Loops
        added with ``robust=False``, or with ``loop_kernel="none"``, weigh 1.
        """
        e = self.loop_residuals()
        m = _m_estimator(self.loop_kernel, self.loop_kernel_k)
        return np.array(
            [
                m.weight(float(x)) if (m is not None and loop.robust) else 1.0
                for x, loop in zip(e, self._loops)
            ],
            dtype=np.float64,
        )

    def write_g2o(self, path: str | os.PathLike) -> Path:
        """Write the graph in g2o's format (``gtsam.writeG2o``), atomically; returns the path.

        ``VERTEX_SE3:QUAT`` lines: every pose at the latest estimate (see :meth:`loop_residuals`);
        ``EDGE_SE3:QUAT`` lines: every between-factor (odometry, ICP, loops) with its Gaussian
        information, which g2o stores translation first. Priors and kernels are not part of g2o
        (``writeG2o`` writes neither), so the file is the raw measurements:
        ``gtsam.readG2o(path, True)`` gives back as many poses as :attr:`keys` and as many factors
        as edges plus loops. ``writeG2o`` prints 6 significant digits (1234.57 m: 5 mm at 1 km;
        quaternions to ~1e-6), so the file is an export for g2o tools, not an exact checkpoint.
        Written through :func:`caelo_graph.io.files.atomic_path`.
        """
        if not self._initial:
            raise GeometryError("PoseGraph.write_g2o: the graph has no poses")
        values = self._latest_values()
        try:
            with atomic_path(path, suffix=".g2o", what="the graph") as tmp:
                gtsam.writeG2o(self._plain_between, values, str(tmp))
        except RuntimeError as err:
            raise OutputError(f"{path}: gtsam.writeG2o failed: {_first_line(err)}") from None
        return Path(path)

    def marginals(self, key: int) -> np.ndarray:
        """(6, 6) float64 marginal covariance of ``key`` at the latest estimate.

        Tangent order is GTSAM's ``[rx, ry, rz, tx, ty, tz]`` (rad, m), right perturbation (the
        pose's own frame). Before any solve the estimate is the initial guesses.
        """
        k = self._require(key, "marginals")
        self._check_anchored()
        values = self._latest_values()
        try:
            return np.asarray(gtsam.Marginals(self._graph, values).marginalCovariance(k))
        except RuntimeError as err:
            raise GeometryError(f"PoseGraph.marginals: GTSAM failed: {_first_line(err)}") from None

