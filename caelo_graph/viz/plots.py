"""Matplotlib figures (imported lazily; Agg backend, files only)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _figure(figsize: tuple[float, float]):
    """A figure on matplotlib's Agg canvas without importing pyplot (~1 s of a one-frame run)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def plot_trajectory(
    path: str | Path,
    estimate: np.ndarray,
    ground_truth: np.ndarray | None = None,
    keyframes: list[int] | None = None,
    title: str = "",
    extra: dict[str, np.ndarray] | None = None,
    loops: list[tuple[int, int]] | None = None,
    plane: tuple[int, int] = (0, 2),
) -> None:
    """Top view of the poses, keyframes marked, accepted loops drawn as lines between the two
    poses of the estimate. Written atomically.

    plane: the two position axes of the top view: (0, 2) for KITTI camera-frame poses (x right,
    z forward), (0, 1) for LiDAR-frame poses (x forward, y left)."""
    a, b = plane
    names = "xyz"
    fig = _figure((6.5, 6.0))
    ax = fig.add_subplot(1, 1, 1)
    if ground_truth is not None:
        ax.plot(ground_truth[:, a, 3], ground_truth[:, b, 3], "k-", lw=2, label="ground truth")
    for name, poses in (extra or {}).items():
        ax.plot(poses[:, a, 3], poses[:, b, 3], "--", lw=1, label=name)
    ax.plot(estimate[:, a, 3], estimate[:, b, 3], "-", color="tab:red", lw=1.5, label="estimate")
    if keyframes:
        k = np.asarray(keyframes)
        ax.plot(estimate[k, a, 3], estimate[k, b, 3], "o", color="tab:blue", ms=4, label="keyframes")
    for n, (i, j) in enumerate(loops or []):
        ax.plot(estimate[[i, j], a, 3], estimate[[i, j], b, 3], "-", color="tab:green", lw=1.2,
                label=f"loops ({len(loops or [])})" if n == 0 else None)
    ax.plot(estimate[0, a, 3], estimate[0, b, 3], "ks", ms=6, label="start")
    ax.set_xlabel(f"{names[a]} [m]")
    ax.set_ylabel(f"{names[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    save_figure(fig, path)


def save_figure(fig, path: str | Path, dpi: float | str = 110) -> None:
    """``fig.savefig`` through :func:`caelo_graph.io.files.atomic_path`: no half-written PNG is left."""
    from caelo_graph.io.files import atomic_path

    with atomic_path(path, suffix=Path(path).suffix or ".png") as tmp:
        fig.savefig(tmp, dpi=dpi)


def backend_figures(runs: dict, gt: np.ndarray | None, keyframes: list[int], title: str = ""):
    """Trajectories (top view, LiDAR x-y) and per-frame RTE / RRE of several back ends; returns the figure."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    ax = axes[0]
    if gt is not None:
        ax.plot(gt[:, 0, 3], gt[:, 1, 3], "k-", lw=2.5, label="ground truth")
    for name, r in runs.items():
        # Estimates start at the identity; draw them from the ground truth's first pose.
        anchor = gt[0] @ np.linalg.inv(r.poses[0]) if gt is not None else np.eye(4)
        p = anchor @ r.poses
        ax.plot(p[:, 0, 3], p[:, 1, 3], lw=1.2, label=name)
    if keyframes and gt is not None:
        k = np.asarray(keyframes)
        ax.plot(gt[k, 0, 3], gt[k, 1, 3], "o", ms=3, color="gray", label="keyframes (on GT)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=7)
    ax.set_title(title or "trajectories")
    for ax, attr, label in ((axes[1], "rte_per_frame", "RTE [m]"), (axes[2], "rre_per_frame", "RRE [deg]")):
        for name, r in runs.items():
            vals = getattr(r, attr)
            if vals.size:
                ax.plot(np.arange(1, len(vals) + 1), vals, lw=1, label=name)
        for k in keyframes[1:]:
            ax.axvline(k, color="gray", lw=0.4, alpha=0.5)
        ax.set_xlabel("frame (pair k-1, k); grey lines: keyframes")
        ax.set_ylabel(label)
        ax.set_yscale("log")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig
