"""A second drive, or a second session, in a saved session's map frame: ``odom --prior-map`` and
``merge``.

``odom --prior-map DIR`` (:func:`relocalise_run`): the drive runs as any other (its own loops
and back end); then its keyframes are relocalised in the session in order
(:class:`caelo_graph.loops.session.Relocaliser`: the whole database until the first keyframe that
verifies, the fix; near the predicted pose after it), each scan read again and put through the
run's front end. One graph (:func:`caelo_graph.backend.joint.solve_in_map`) then holds the map's
keyframes fixed, the drive's own edges and every inter-session loop (DCS); its solution is the
drive in the map frame, every frame included (those before the fix ride on the drive's own
edges). A drive that never verifies keeps its own frame (``fixed: false``).

``merge A B`` (:func:`merge_sessions`): B's keyframe entries are relocalised in A the same way
(their stored keypoints, descriptors and EIPs; no scan, so no second description at a yaw beyond
``redescribe_above_deg``), and B's keyframe chain (its saved poses, :func:`keyframe_chain`) with
those loops goes into the same graph: B's entries in A's frame, appended to A's.

Frames: poses (4, 4) float64, a run's LiDAR poses (world = its first frame's LiDAR frame); the
map frame is the session's (the LiDAR frame of its first frame).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from caelo_graph import se3
from caelo_graph.loops.session import Relocaliser, Session
from caelo_graph.loops.verification import LoopClosure

log = logging.getLogger(__name__)

#: A loop whose DCS weight at the solution falls below this counts as switched off.
SWITCHED_OFF = 0.5
HELD = "fixed: each map keyframe under a 1e-6 rad / 1e-6 m prior"
#: RANSAC iterations a relocalisation candidate gets (the matching section's 10,000 is for
#: neighbouring frames; a wrong place of the global search is given up sooner). Measured with
#: scripts/eval_reloc.py: the same fixes at 1,000 and 10,000 (docs/results.md, Saved sessions).
RANSAC_ITERATIONS = 1000
#: The farthest apart (m) a relocalisation pair's sensors may be (loops.max_distance_m, 4.5 m, keeps
#: loops between near scans; a map's keyframes lie 10-20 m apart). Measured the same way: 6/6
#: drives fixed instead of 4/6, no false fix in other scenes.
MAX_DISTANCE_M = 10.0


@dataclass(frozen=True)
class Placement:
    """poses: (N, 4, 4) the drive in the map frame, or None (not fixed: keep its own poses);
    summary: metrics.json's ``relocalisation``."""

    poses: np.ndarray | None
    summary: dict[str, Any]


def relocaliser_for(session: Session, cfg: Any, describer: object | None,
                    max_distance_m: float = MAX_DISTANCE_M) -> Relocaliser:
    """A :class:`Relocaliser` over ``session`` with the pipeline config's sections; a query keeps
    its ``loops.database_keypoints`` best keypoints (as the database does), each candidate gets
    :data:`RANSAC_ITERATIONS` and a pair may be ``max_distance_m`` apart (0: the loops')."""
    return Relocaliser(session, cfg.loops, cfg.matching, cfg.registration, describer, cfg.loops.sensor_height_m,
                       query_keypoints=cfg.loops.database_keypoints, ransac_iterations=RANSAC_ITERATIONS,
                       max_distance_m=max_distance_m)


def _inter_session(session: Session, loops: list[LoopClosure]) -> tuple[dict[int, np.ndarray], list[Any]]:
    from caelo_graph.backend.joint import InterSessionLoop

    by_index = {e.index: e.pose for e in session.entries}
    used = [c for c in loops if c.accepted and c.edge is not None]
    return by_index, [InterSessionLoop(c.match, c.query, c.edge.T_i_j, c.edge.information) for c in used]


def place(session: Session, rel: Relocaliser, own: np.ndarray, edges: list[Any], backend: Any
          ) -> tuple[np.ndarray | None, dict[str, Any]]:
    """The joint solve after the queries: ``own`` (N, 4, 4) the drive's poses in its frame,
    ``edges`` its own factors; returns the poses in the map frame (None without a fix) and the
    summary (:meth:`Relocaliser.summary` with the loops the kernel switched off)."""
    from caelo_graph.backend.joint import solve_in_map

    summary = {**rel.summary(), "map_poses": HELD}
    if rel.first_fix is None:
        return None, summary
    map_poses, loops = _inter_session(session, rel.loops)
    first = loops[0]
    T_map_o = map_poses[first.map_index] @ first.T_m_k @ se3.inverse(own[first.frame])
    sol = solve_in_map(map_poses, T_map_o @ own, edges, loops, backend)
    off = int(np.count_nonzero(sol.loop_weights < SWITCHED_OFF))
    summary["loops_switched_off"] = off
    summary["loop_weight_min"] = float(sol.loop_weights.min())
    return sol.poses, summary


def relocalise_run(session: Session, odometry: Any, seq: Any, result: Any, cfg: Any,
                   max_distance_m: float = MAX_DISTANCE_M) -> Placement:
    """``odom --prior-map``: the run's keyframes (``result.keyframes``, scans ``seq[k]`` read again,
    front end ``odometry.front_end``) queried in order, then :func:`place` with the run's graph
    edges (:func:`caelo_graph.backend.trajectory.graph_edges`). Logs a warning when no keyframe
    verified."""
    from caelo_graph.backend.trajectory import graph_edges

    rel = relocaliser_for(session, cfg, odometry.describer, max_distance_m)
    own = np.asarray(result.poses, dtype=np.float64)
    for k in result.keyframes:
        if k >= len(own):
            continue
        scan = seq[k]
        fe = odometry.front_end(scan)
        rel.query(k, scan, fe.keypoints, fe.descriptors, fe.eips, own[k])
    edges = graph_edges(result.edges, result.keyframe_edges, result.loop_edges, cfg)
    poses, summary = place(session, rel, own, edges, cfg.backend)
    if poses is None:
        log.warning("--prior-map: no keyframe of %s verified in the map (%d queried, %d map keyframes): "
                    "poses.txt stays in the drive's own frame (relocalisation.fixed: false)",
                    getattr(seq, "name", "the drive"), len(rel.query_ms), len(session.entries))
    return Placement(poses, summary)


def merge_sessions(a: Session, b: Session, cfg: Any) -> tuple[list[Any], dict[str, Any]]:
    """B's entries placed in A's frame and appended to A's (their frame indices moved past A's,
    ``index_offset``); the summary as :func:`place`'s. Raises :class:`SessionError` when no
    entry of B verifies in A (nothing to join them by)."""
    from caelo_graph.backend.joint import keyframe_chain
    from caelo_graph.loops.session import SessionError

    rel = relocaliser_for(a, cfg, None)
    own = b.poses
    # B's entries as frames 0..K-1 of a drive: the loops and the chain speak of positions.
    for n, e in enumerate(b.entries):
        rel.query_entry(e, own[n], index=n)
    poses, summary = place(a, rel, own, keyframe_chain(own), cfg.backend)
    if poses is None:
        raise SessionError(f"merge: no keyframe of the second session verified in the first "
                           f"({len(b.entries)} queried; rejected {summary['rejected']}): nothing joins them")
    offset = max(e.index for e in a.entries) + 1 if a.entries else 0
    moved = [dataclasses.replace(e, index=e.index + offset, pose=poses[n], position=poses[n][:3, 3].copy())
             for n, e in enumerate(b.entries)]
    summary["index_offset"] = offset
    summary["first_fix_frame"] = None if rel.first_fix is None else b.entries[rel.first_fix].index
    return list(a.entries) + moved, summary
