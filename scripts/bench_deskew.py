"""Deskewing on a fast synthetic drive with exact truth, and its cost.

The same route (``synthetic.speed_mps``, turns included) is simulated twice: each scan in one
instant (undistorted) and over a 0.1 s turn (``synthetic.sweep_s = 0.1``, distorted). Our
odometry runs on the undistorted scans, on the distorted ones with ``data.deskew=off`` and with
``data.deskew=on``; KISS-ICP runs on the distorted scans with its own deskew (per-point
timestamps passed). ATE (SE(3)-aligned, m) against the ground truth at each method's reference
time: mid-scan for ours (``gt_poses``), the scan's end for KISS-ICP (its deskew's reference; also
shown against mid-scan). Deskewing's cost a frame (``ms_per_frame_total`` of ``metrics.json``'s
``deskew``): the medians of the pipeline's first pass and of the keypoints' and edges' refit, plus
the keyframe ICP's redo spread over the frames; and :func:`caelo_graph.frontend.deskew.deskew_points`
alone on a full scan.

With ``--kitti-raw DIR`` (a folder of KITTI raw ``.bin`` scans, not motion-compensated; e.g.
``python ../shared/data/unpack_kitti.py OUT --set kitti_raw_packed`` then ``OUT/drive_a/velodyne``)
the map's sharpness with deskew on and off: the mean point-to-plane residual of the fused map
(0.1 m voxels; each voxel centroid against the plane of its 12 nearest neighbours), no GT needed.

With ``--newer-college DIR`` (``../shared/data/real_sensors/newer_college_os1``) our deskewing of its
raw points against the source's own deskewed points (:func:`newer_college`).

    python scripts/bench_deskew.py --frames 120 --speed 18 --seed 2 [--kitti-raw DIR] [--newer-college DIR]
        [--skip-synthetic] [--skip-kiss]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from caelo_graph import se3
from caelo_graph.config import load_config
from caelo_graph.evaluation import evaluate
from caelo_graph.frontend.deskew import deskew_points
from caelo_graph.pipeline import Odometry, run
from caelo_graph.sim.synthetic import SyntheticSequence


def cached(seq: SyntheticSequence) -> list:
    """Every scan of ``seq``, generated once (points kept as float32 to halve the memory)."""
    return [dataclasses.replace(s, points=s.points.astype(np.float32)) for s in seq]


def scans_of(store: list):
    for s in store:
        yield dataclasses.replace(s, points=s.points.astype(np.float64))


def ours(store: list, deskew: str, compensated: bool) -> tuple[np.ndarray, dict]:
    cfg = load_config(None, [f"data.deskew={deskew}"])
    result = run(scans_of(store), cfg, odometry=Odometry(cfg, motion_compensated=compensated))
    return result.poses, result.deskew


def kiss(store: list) -> np.ndarray:
    from kiss_icp.config import load_config as kiss_config
    from kiss_icp.kiss_icp import KissICP

    odo = KissICP(kiss_config(None))
    poses = []
    for s in scans_of(store):
        odo.register_frame(s.points, s.time.astype(np.float64))
        poses.append(np.array(odo.last_pose, dtype=np.float64))
    return np.stack(poses)


def sharpness(centroids: np.ndarray, k: int = 12) -> float:
    """Mean distance (m) of each point to the least-squares plane of its ``k`` nearest neighbours."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(centroids).query(centroids, k=k)
    nb = centroids[idx]  # (M, k, 3)
    centred = nb - nb.mean(axis=1, keepdims=True)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    normal = vt[:, -1, :]
    return float(np.mean(np.abs(np.einsum("mj,mj->m", centroids - nb.mean(axis=1), normal))))


def kitti_raw(folder: str) -> None:
    from caelo_graph.io.folders import FolderSequence
    from caelo_graph.runs.outputs import build_map, map_steps

    seq = FolderSequence(folder)
    for mode in ("off", "on"):
        cfg = load_config(None, [f"data.deskew={mode}"])
        t = time.perf_counter()
        result = run(seq, cfg)
        vmap = build_map(seq, result.poses, 0.1, 80.0, steps=map_steps(result))
        c = vmap.centroids()[0]
        travelled = float(np.sum(np.linalg.norm(np.diff(result.poses[:, :3, 3], axis=0), axis=1)))
        print(f"KITTI raw {len(seq)} scans, deskew {mode:3s}: map sharpness {sharpness(c) * 100:.2f} cm "
              f"({len(c)} voxels, {travelled:.0f} m driven, time {result.deskew['time_source']}, "
              f"{time.perf_counter() - t:.0f} s)")


def source_motion(raw: np.ndarray, theirs: np.ndarray, time: np.ndarray, bins: int = 10) -> np.ndarray:
    """The motion over 0.1 s that the source's deskewing applied (4x4): ``theirs[i]`` is
    ``raw[i]`` moved into the source's frame, so a rigid fit of each 10 ms slice of the turn gives
    the source's pose at that time; the motion is that from the first slice's to the last's."""
    b = np.minimum((time / (time.max() / bins + 1e-12)).astype(np.int64), bins - 1)
    first, last = b == 0, b == bins - 1
    T0, T1 = se3.kabsch(raw[first], theirs[first]), se3.kabsch(raw[last], theirs[last])
    span = float(time[last].mean() - time[first].mean())
    return se3.exp(se3.log(se3.relative(T0, T1)) * 0.1 / span)


def newer_college(folder: str) -> list[dict]:
    """Our deskewing of ``raw_0N.bin`` with ``times_0N.bin`` against the source's ``deskewed_0N.bin``
    (the same points in the same order, in the Ouster sensor frame: x, y turned 180 deg): each point's
    distance (m) after a rigid fit of the whole cloud, for the raw points and for ours deskewed with
    the source's own motion over the scan (:func:`source_motion`), at our reference time."""
    from caelo_graph.frontend.deskew import scan_time

    out = []
    for n in range(3):
        raw = np.fromfile(f"{folder}/raw_0{n}.bin", np.float32).reshape(-1, 3).astype(np.float64)
        theirs = np.fromfile(f"{folder}/deskewed_0{n}.bin", np.float32).reshape(-1, 3).astype(np.float64)
        t, source = scan_time(raw, np.fromfile(f"{folder}/times_0{n}.bin", np.float32))
        motion = source_motion(raw, theirs, t)
        row = {"scan": n, "time": source, "motion_m": float(np.linalg.norm(motion[:3, 3])),
               "motion_deg": float(np.degrees(se3.rotation_angle(motion[:3, :3])))}
        t_az = scan_time(raw, None)[0]  # the time read from the azimuth instead
        for name, pts in (("raw", raw), ("ours", deskew_points(raw, t, motion, 0.1)),
                          ("ours_azimuth", deskew_points(raw, t_az, motion, 0.1))):
            d = np.linalg.norm(se3.transform_points(se3.kabsch(pts, theirs), pts) - theirs, axis=1)
            row[name] = (float(np.median(d)), float(np.percentile(d, 90)))
        out.append(row)
        print(f"Newer College OS1 scan {n} ({source} time; the source's motion {row['motion_m']:.2f} m, "
              f"{row['motion_deg']:.1f} deg a turn): distance to the source's deskewed points, median / p90: "
              f"raw {row['raw'][0] * 100:.1f} / {row['raw'][1] * 100:.1f} cm, ours {row['ours'][0] * 100:.1f} / "
              f"{row['ours'][1] * 100:.1f} cm (azimuth time {row['ours_azimuth'][0] * 100:.1f} / "
              f"{row['ours_azimuth'][1] * 100:.1f} cm)")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--speed", type=float, default=18.0, help="synthetic.speed_mps")
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--route", default="open")
    ap.add_argument("--kitti-raw", metavar="DIR", help="a folder of KITTI raw .bin scans: map sharpness on/off")
    ap.add_argument("--newer-college", metavar="DIR", help="newer_college_os1 of ../shared/data/real_sensors: "
                    "our deskewing against the source's")
    ap.add_argument("--skip-synthetic", action="store_true", help="only the KITTI raw / Newer College parts")
    ap.add_argument("--skip-kiss", action="store_true", help="no KISS-ICP run")
    args = ap.parse_args()
    if args.kitti_raw:
        kitti_raw(args.kitti_raw)
    if args.newer_college:
        newer_college(args.newer_college)
    if args.skip_synthetic:
        return
    kw = dict(frames=args.frames, seed=args.seed, route=args.route, speed_mps=args.speed)
    t0 = time.perf_counter()
    dist_seq = SyntheticSequence(sweep_s=0.1, **kw)
    still_seq = SyntheticSequence(**kw)
    gt = dist_seq.gt_poses
    steps = np.linalg.inv(gt[:-1]) @ gt[1:]
    yaw = np.degrees(np.abs(np.arctan2(steps[:, 1, 0], steps[:, 0, 0])))
    print(f"drive: {args.frames} frames, {dist_seq.path_length_m:.0f} m, speed {args.speed} m/s +- 15 %, "
          f"yaw per frame max {yaw.max():.1f} deg, mean {yaw.mean():.2f} deg")
    dist, still = cached(dist_seq), cached(still_seq)
    print(f"simulated both drives in {time.perf_counter() - t0:.0f} s")
    rows = {}
    for name, store, mode, comp in (("undistorted", still, "off", True), ("distorted, deskew off", dist, "off", False),
                                    ("distorted, deskew on", dist, "on", False)):
        t = time.perf_counter()
        poses, info = ours(store, mode, comp)
        rows[name] = evaluate(gt, poses).ate_m
        extra = (f", deskew {info['ms_per_frame_total']:.2f} ms/frame: first pass {info['ms_per_frame_median']:.2f}"
                 f" + keypoints and edge refit {info['refit_ms_per_frame_median']:.2f} (medians) + keyframe"
                 f" ICP's redo {info['redo_ms_per_frame_mean']:.2f} (mean)") if info.get("deskewed") else ""
        if info.get("deskewed"):
            cost = info["ms_per_frame_total"]
        print(f"ours, {name:24s} ATE {rows[name]:.3f} m  ({time.perf_counter() - t:.0f} s{extra})")
    end = dist_seq.T_world_map @ dist_seq._poses_at(np.arange(args.frames) / 10.0 + 0.05)
    k_end = float("nan")
    if not args.skip_kiss:
        kp = kiss(dist)
        k_end, k_mid = evaluate(end, kp).ate_m, evaluate(gt, kp).ate_m
        print(f"KISS-ICP, distorted, its deskew  ATE {k_end:.3f} m at scan end (its reference), {k_mid:.3f} m vs mid-scan GT")
    scan = dist_seq[args.frames // 2]
    deskew_points(scan.points, scan.time, steps[0], 0.1)  # compile
    times = []
    for _ in range(20):
        t = time.perf_counter()
        deskew_points(scan.points, scan.time, steps[0], 0.1)
        times.append((time.perf_counter() - t) * 1e3)
    print(f"deskew_points on a {len(scan.points)}-point scan: {np.median(times):.2f} ms (median of 20)")
    on, off, und = rows["distorted, deskew on"], rows["distorted, deskew off"], rows["undistorted"]
    print(f"targets: on <= 1.1 x undistorted: {on:.3f} <= {1.1 * und:.3f} {'met' if on <= 1.1 * und else 'NOT met'}; "
          f"on < off: {'met' if on < off else 'NOT met'}" + ("" if args.skip_kiss else
          f"; on <= KISS-ICP: {on:.3f} <= {k_end:.3f} {'met' if on <= k_end else 'NOT met'}")
          + f"; cost <= 3 ms a frame: {cost:.2f} {'met' if cost <= 3 else 'NOT met'}")


if __name__ == "__main__":
    main()
