"""Maps that last: a saved session (the keyframe database and its poses), and relocalisation of a
new drive in it.

A session folder (results-folder rules, :class:`caelo_graph.io.results.ResultsFolder`) holds
``session.json`` (format name and :data:`VERSION`, the config, the weights' SHA-256, the sensor
geometry, per keyframe its index and stamp) and ``database.npz`` (no pickle; loaded with
``allow_pickle=False``): every keyframe entry's keypoints, descriptors, EIPs, context, ring key
and its pose ``T_map_k`` in the session's map frame (the LiDAR frame of the run's first frame;
its ``poses.txt`` holds the same poses, in the camera frame with a KITTI calibration). The
entries' satellites are not kept: relocalisation verifies keyframes only.

Relocalisation (:class:`Relocaliser`): until the first fix, each keyframe of the new drive is
searched against the whole database (no position prior; the context's best column shift is the
yaw hypothesis, so every yaw is tried, and the second hypothesis as loops do) and verified as a
loop is (:class:`caelo_graph.loops.verification.Verifier`: RANSAC, EIP ICP, the gates). The first
accepted pair is the fix; from then on each keyframe is searched near the pose the fix predicts.
Every accepted pair is an inter-session loop ``T_m_k`` (map keyframe m, drive keyframe k).

In the map frame: :mod:`caelo_graph.loops.prior_map` (``odom --prior-map``, ``merge``), one
joint graph with the map held fixed (:mod:`caelo_graph.backend.joint`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph import se3
from caelo_graph.config import LoopConfig, MatchingConfig, RegistrationConfig
from caelo_graph.errors import DatasetError
from caelo_graph.loops.context import best_by_context, polar_context, ring_key
from caelo_graph.loops.database import KeyframeEntry, voxelised
from caelo_graph.loops.verification import LoopClosure, LoopStats, Verifier
from caelo_graph.types import Descriptors, Keypoints, Scan

log = logging.getLogger(__name__)

FORMAT = "caelo-graph-session"
VERSION = 1
META_FILE = "session.json"
ARRAYS_FILE = "database.npz"
#: The config sections whose values decide whether a saved database can be searched by a drive.
GEOMETRY_SECTIONS = ("projection",)
CONTEXT_KEYS = ("context_source", "rings", "sectors", "max_range_m", "sensor_height_m")
#: The run's outputs a session keeps a copy of.
SESSION_COPIES = ("poses.txt", "map.ply", "graph.g2o")


class SessionError(DatasetError):
    """A session folder that cannot be read, or was made with other weights or geometry."""


@dataclass(frozen=True)
class Session:
    """A loaded session: ``entries`` (their ``pose`` is ``T_map_k``) and what made them (``meta``)."""

    entries: list[KeyframeEntry]
    meta: dict[str, Any]

    @property
    def poses(self) -> np.ndarray:
        """(K, 4, 4) float64 keyframe poses, map frame."""
        return np.stack([e.pose for e in self.entries]) if self.entries else np.zeros((0, 4, 4))


def session_meta(cfg: Any, weights_sha256: dict[str, str | None]) -> dict[str, Any]:
    """What made a session, from the pipeline config: the config, the weights' SHA-256 by name, the
    sensor geometry (the ``projection`` section) and the place context's parameters."""
    from caelo_graph.config.loading import config_to_dict

    d = config_to_dict(cfg)
    return {
        "format": FORMAT, "version": VERSION, "config": d, "weights_sha256": dict(weights_sha256),
        "geometry": {f"{s}.{k}": v for s in GEOMETRY_SECTIONS for k, v in d[s].items()},
        "context": {k: d["loops"][k] for k in CONTEXT_KEYS},
    }


def entries_in_map(entries: list[KeyframeEntry], poses: np.ndarray) -> list[KeyframeEntry]:
    """The database entries with their pose set to the run's final pose of their frame
    (``poses`` (N, 4, 4), the frame of poses.txt) and their satellites dropped."""
    return [dataclasses.replace(e, pose=np.array(poses[e.index], dtype=np.float64), satellites=())
            for e in entries if e.index < len(poses)]


def _arrays(entries: list[KeyframeEntry]) -> dict[str, np.ndarray]:
    def cat(name: str, cols: int, dtype: Any) -> np.ndarray:
        parts = [getattr(e, name) for e in entries]
        return np.concatenate(parts).astype(dtype) if parts else np.zeros((0, cols), dtype)

    return {
        "index": np.array([e.index for e in entries], np.int64),
        "stamp": np.array([e.stamp for e in entries], np.float64),
        "travelled_m": np.array([e.travelled_m for e in entries], np.float64),
        "pose": np.stack([e.pose for e in entries]) if entries else np.zeros((0, 4, 4)),
        "context": np.stack([e.context for e in entries]).astype(np.float32) if entries else np.zeros((0, 0, 0), np.float32),
        "key": np.stack([e.key for e in entries]).astype(np.float32) if entries else np.zeros((0, 0), np.float32),
        "n_keypoints": np.array([len(e.keypoints) for e in entries], np.int64),
        "n_eips": np.array([len(e.eips) for e in entries], np.int64),
        "keypoints": cat("keypoints", 3, np.int16),
        "descriptors": cat("descriptors", entries[0].descriptors.shape[1] if entries else 0, np.float16),
        "eips": cat("eips", 3, np.int16),
    }


def write_session(staging: Path, entries: list[KeyframeEntry], meta: dict[str, Any]) -> list[str]:
    """Write ``session.json`` and ``database.npz`` into ``staging`` (a results folder's staging
    folder, moved into place by its commit). Every entry needs its map-frame ``pose``."""
    from caelo_graph.io.files import atomic_path, write_text_atomic

    if any(e.pose is None for e in entries):
        raise ValueError("write_session: every entry needs its map-frame pose (entries_in_map)")
    with atomic_path(staging / ARRAYS_FILE) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **_arrays(entries))
    body = {**meta, "keyframes": len(entries), "frames": [int(e.index) for e in entries]}
    write_text_atomic(staging / META_FILE, json.dumps(body, indent=1) + "\n")
    return [META_FILE, ARRAYS_FILE]


def save_session(out: str | Path, entries: list[KeyframeEntry], meta: dict[str, Any],
                 copies: list[Path] = (), overwrite: bool = False, data: list[Path] = ()) -> Path:
    """Write a session into the folder ``out`` under the results-folder rules (a new or empty
    folder, or an earlier session with ``overwrite``; staged, then moved into place and marked):
    :func:`write_session`'s files and ``copies`` (the run's ``map.ply``, ``graph.g2o``,
    ``poses.txt``, those that exist). ``data``: the inputs no output may lie in. Returns the folder."""
    import shutil

    from caelo_graph.io.results import ResultsFolder

    copies = [Path(c) for c in copies if Path(c).is_file() and Path(c).name in SESSION_COPIES]
    writes = [META_FILE, ARRAYS_FILE, *SESSION_COPIES]
    folder = ResultsFolder.open(out, "session", overwrite=overwrite, data=data, writes=writes)
    try:
        staging = folder.staging()
        write_session(staging, entries, meta)
        for c in copies:
            shutil.copyfile(c, staging / c.name)
        folder.commit("complete", {"session": {"format": FORMAT, "version": VERSION}})
    except BaseException:
        folder.abandon()
        raise
    return folder.path


def save_run_session(out: str | Path, odometry: Any, poses: np.ndarray, cfg: Any, run_folder: Path,
                     overwrite: bool = False, data: list[Path] = ()) -> Path:
    """``odom --save-map DIR``: the run's loop database (``odometry.loops``) at the run's final
    ``poses`` (those of its poses.txt), what made it, and copies of the run's poses.txt, map.ply and
    graph.g2o from ``run_folder``, saved by :func:`save_session`."""
    from caelo_graph.runs.outputs import resolved_weights

    if getattr(odometry, "loops", None) is None:
        raise SessionError("--save-map needs the loop database: add --loops")
    _, weights = resolved_weights(cfg)
    meta = session_meta(cfg, {name: rec.get("sha256") for name, rec in weights.items()})
    entries = entries_in_map(odometry.loops.database, poses)
    return save_session(out, entries, meta, [Path(run_folder) / n for n in SESSION_COPIES], overwrite, data)


def read_meta(folder: str | Path, flag: str = "--prior-map") -> dict[str, Any]:
    """``session.json`` of a session folder, checked for the format and version (one line, that
    starts with ``flag`` and the folder, else)."""
    f = Path(folder).expanduser() / META_FILE
    try:
        meta = json.loads(f.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SessionError(f"{flag} {folder}: no {META_FILE}; not a session saved with --save-map") from None
    except (OSError, ValueError) as err:
        raise SessionError(f"{flag} {folder}: {META_FILE} cannot be read ({err})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise SessionError(f"{flag} {folder}: {META_FILE} is not a caelo-graph session")
    if meta.get("version") != VERSION:
        raise SessionError(f"{flag} {folder}: session format version {meta.get('version')!r}; "
                           f"this caelo-graph reads version {VERSION}")
    return meta


def check_compatible(meta: dict[str, Any], now: dict[str, Any], where: str) -> None:
    """Refuse (one line) a session made with other weights, sensor geometry or place context than
    ``now`` (:func:`session_meta` of the drive's config)."""
    for name, sha in now["weights_sha256"].items():
        old = meta.get("weights_sha256", {}).get(name)
        if old != sha:
            raise SessionError(f"{where}: made with other {name} weights (SHA-256 "
                               f"{str(old)[:12]}..., this run {str(sha)[:12]}...); use the same weights")
    for part in ("geometry", "context"):
        old, new = meta.get(part, {}), now[part]
        diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        if diff:
            raise SessionError(f"{where}: made with another sensor {part} ({diff[0]}: "
                               f"{_short(old, diff[0])} there, {_short(new, diff[0])} here)")


def _short(d: dict[str, Any], key: str) -> str:
    return json.dumps(d.get(key))[:60]


def load_session(folder: str | Path, now: dict[str, Any] | None = None, flag: str = "--prior-map") -> Session:
    """The session saved in ``folder``; with ``now`` (:func:`session_meta` of this run) a session
    made with other weights or geometry is refused in one line. Arrays are checked for shape."""
    meta = read_meta(folder, flag)
    if now is not None:
        check_compatible(meta, now, f"{flag} {folder}")
    try:
        with np.load(Path(folder).expanduser() / ARRAYS_FILE, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise SessionError(f"{flag} {folder}: {ARRAYS_FILE} cannot be read ({err})") from None
    return Session(_entries(a, f"{flag} {folder}"), meta)


def _entries(a: dict[str, np.ndarray], where: str) -> list[KeyframeEntry]:
    need = ("index", "stamp", "travelled_m", "pose", "context", "key", "n_keypoints", "n_eips",
            "keypoints", "descriptors", "eips")
    missing = [k for k in need if k not in a]
    n = len(a.get("index", ()))
    if missing or any(len(a[k]) != n for k in need[:8]) or a["pose"].shape[1:] != (4, 4) \
            or int(a["n_keypoints"].sum()) != len(a["keypoints"]) or int(a["n_eips"].sum()) != len(a["eips"]) \
            or len(a["descriptors"]) != len(a["keypoints"]):
        raise SessionError(f"{where}: {ARRAYS_FILE} is damaged (missing or mismatched arrays)")
    kp_at = np.concatenate([[0], np.cumsum(a["n_keypoints"])])
    eip_at = np.concatenate([[0], np.cumsum(a["n_eips"])])
    out = []
    for i in range(n):
        T = a["pose"][i]
        out.append(KeyframeEntry(
            index=int(a["index"][i]), stamp=float(a["stamp"][i]), position=T[:3, 3].copy(),
            travelled_m=float(a["travelled_m"][i]), context=a["context"][i], key=a["key"][i],
            keypoints=a["keypoints"][kp_at[i]:kp_at[i + 1]], descriptors=a["descriptors"][kp_at[i]:kp_at[i + 1]],
            eips=a["eips"][eip_at[i]:eip_at[i + 1]], pose=T.copy()))
    return out


# ------------------------------------------------------------------------------------------------
# Relocalisation
# ------------------------------------------------------------------------------------------------


@dataclass
class Relocaliser:
    """Searches a drive's keyframes in a saved session (see the module docstring).

    Feed keyframes in order with :meth:`query` (their odometry pose ``T_o_k`` in the drive's own
    frame); :attr:`loops` lists the accepted inter-session loops (edge ``i`` = the map keyframe,
    ``j`` = the drive's keyframe, ``T_i_j``), :attr:`first_fix` the first fixed keyframe.
    ``query_keypoints``: a query keeps its best this many keypoints by score (the database keeps
    ``database_keypoints``), so that its second description and RANSAC cost less; 0: all.
    ``ransac_iterations``: the most RANSAC iterations a candidate gets (below the matching
    section's ``max_iterations``: a wrong place of the global search is given up sooner); 0: the
    matching section's. ``max_distance_m``: the farthest apart a verified pair's two sensors may
    be (0: ``loops.max_distance_m``; a fix needs no near pair, and a map's keyframes lie some
    10-20 m apart).
    """

    session: Session
    cfg: LoopConfig
    matching: MatchingConfig
    registration: RegistrationConfig
    describer: object | None = None
    sensor_height_m: float = 1.73
    loops: list[LoopClosure] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)
    first_fix: int | None = None
    T_map_o: np.ndarray | None = None  # the drive's own frame in the map frame, from the last fix
    query_ms: list[float] = field(default_factory=list)
    query_keypoints: int = 0
    ransac_iterations: int = 0
    max_distance_m: float = 0.0

    def __post_init__(self) -> None:
        self.stats = LoopStats()
        if self.max_distance_m > 0:
            self.cfg = dataclasses.replace(self.cfg, max_distance_m=self.max_distance_m)
        matching = self.matching
        if 0 < self.ransac_iterations < matching.max_iterations:
            matching = dataclasses.replace(matching, max_iterations=self.ransac_iterations,
                                           min_iterations=min(matching.min_iterations, self.ransac_iterations))
        self.verifier = Verifier(self.cfg, matching, self.registration, self.describer, self.stats)
        self._keys = np.stack([e.key for e in self.session.entries]) if self.session.entries else None

    def query(self, index: int, scan: Scan, keypoints: Keypoints, descriptors: Descriptors, eips: np.ndarray,
              T_o_k: np.ndarray) -> list[LoopClosure]:
        """Search keyframe ``index`` in the session and verify its candidates; returns the accepted
        inter-session loops it gave (the first one before a fix is the fix)."""
        t0 = time.perf_counter()
        c = self.cfg
        source = eips if c.context_source == "eips" else scan.points
        ctx = polar_context(source, c.rings, c.sectors, c.max_range_m, self.sensor_height_m)
        if 0 < self.query_keypoints < len(keypoints):
            best = np.sort(np.argsort(-keypoints.score, kind="stable")[: self.query_keypoints])
            keypoints = Keypoints(keypoints.xyz[best], keypoints.pixel[best], keypoints.score[best])
            descriptors = Descriptors(descriptors.values[best])
        return self._verify(index, scan, keypoints, descriptors, voxelised(eips, c.database_voxel_m), ctx,
                            T_o_k, t0)

    def query_entry(self, entry: KeyframeEntry, T_o_k: np.ndarray, index: int | None = None) -> list[LoopClosure]:
        """:meth:`query` with another session's database entry (its stored keypoints, descriptors,
        voxelised EIPs and context; no scan, so a yaw beyond ``redescribe_above_deg`` cannot be
        described again unless the relocaliser has no describer: then it is refused)."""
        t0 = time.perf_counter()
        n = len(entry.keypoints)
        kp = Keypoints(entry.keypoint_xyz(), np.zeros((n, 2), np.int64), np.zeros(n, np.float32))
        scan = Scan(entry.index if index is None else index, entry.stamp, entry.eip_xyz(),
                    np.zeros(len(entry.eips), np.float32))
        return self._verify(scan.index, scan, kp, Descriptors(entry.descriptors.astype(np.float32)),
                            entry.eip_xyz(), entry.context, T_o_k, t0)

    def _verify(self, index: int, scan: Scan, keypoints: Keypoints, descriptors: Descriptors, vox: np.ndarray,
                ctx: np.ndarray, T_o_k: np.ndarray, t0: float) -> list[LoopClosure]:
        t1 = time.perf_counter()
        cands = self._candidates(ctx, ring_key(ctx), T_o_k)
        self.stats.times_ms["search"] += (time.perf_counter() - t1) * 1e3
        found = []
        for entry, dist, shift in cands:
            closure, _ = self.verifier.verify(index, scan, keypoints, descriptors, vox, ctx, entry, dist, shift)
            if not closure.accepted:
                self.rejected[closure.reason] = self.rejected.get(closure.reason, 0) + 1
                continue
            found.append(closure)
            if self.first_fix is None:
                self.first_fix = index
                log.info("relocalised: keyframe %d in map keyframe %d", index, entry.index)
            self.T_map_o = entry.pose @ closure.edge.T_i_j @ se3.inverse(T_o_k)
            break  # one loop a keyframe: the best context that verifies
        if not cands:
            self.rejected["no candidate"] = self.rejected.get("no candidate", 0) + 1
        self.loops.extend(found)
        self.query_ms.append((time.perf_counter() - t0) * 1e3)
        return found

    def _candidates(self, ctx: np.ndarray, key: np.ndarray, T_o_k: np.ndarray
                    ) -> list[tuple[KeyframeEntry, float, int]]:
        """Before a fix: the ``retrieval_candidates`` nearest ring keys of the whole database;
        after: the entries within ``prior_radius_m`` of the pose the last fix predicts. Of those,
        the ``verify_candidates`` best context distances below ``max_context_distance``."""
        c, entries = self.cfg, self.session.entries
        if self._keys is None:
            return []
        if self.T_map_o is None:
            order = np.argsort(np.linalg.norm(self._keys - key, axis=1), kind="stable")[: c.retrieval_candidates]
        else:
            at = (self.T_map_o @ T_o_k)[:3, 3]
            near = np.linalg.norm(np.stack([e.position for e in entries]) - at, axis=1) <= c.prior_radius_m
            order = np.flatnonzero(near)
        best = best_by_context(ctx, [e.context for e in entries], order, c.max_context_distance,
                               c.verify_candidates)
        return [(entries[n], dist, shift) for n, dist, shift in best]

    def summary(self) -> dict[str, Any]:
        """metrics.json's ``relocalisation`` block."""
        ms = np.array(self.query_ms) if self.query_ms else np.zeros(1)
        return {
            "fixed": self.first_fix is not None, "first_fix_frame": self.first_fix,
            "inter_session_loops": len(self.loops), "rejected": dict(self.rejected),
            "queries": len(self.query_ms), "ms_per_query": float(ms.mean()),
            "ms_per_query_max": float(ms.max()), "map_keyframes": len(self.session.entries),
            "stage_ms_per_query": {k: round(v / max(len(self.query_ms), 1), 2) for k, v in self.stats.times_ms.items()
                                   if k != "anchor"},
        }
