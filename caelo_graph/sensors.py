"""Beam models of common spinning LiDARs, as spherical-ring geometries (``ProjectionConfig``).

The ring of :mod:`caelo_graph.frontend.projection` is built for KITTI's Velodyne HDL-64E (69 x 1800: 64
beams over +2.0..-24.8 deg, 5 safety rows below, 0.2 deg azimuth). :func:`sensor_projection`
returns the ring of another sensor through ``dataclasses.replace`` of the projection section:
``beams``, the vertical field of view, ``cols``, and from them ``rows`` (beams plus the
HDL-64E's share of safety rows, 5/64, at least 1) and the CAE crop (``crop_rows = beams``,
``crop_cols``: ``cols - 8`` rounded down to a multiple of 4, as 1792 for 1800).

Beams are modelled as evenly spaced over the field of view (as for the HDL-64E). Ouster presets
are the current OS1 (rev 6/7) 45 deg uniform field of view in its default 1024 x 10 Hz mode; set
``--set projection.cols=2048`` for the 2048 mode, ``projection.fov_*`` for a Gen 1 unit (33.2 deg).

``--sensor auto`` (the default for bags and folders of scans) infers the ring from the data
instead (:func:`infer_ring`, :mod:`caelo_graph.io.ring_geometry`).

The shipped CAE weights were trained on KITTI's HDL-64E scans (100 scans); a ring of at most
:data:`SPARSE_RING_BEAMS` beams takes the 2D CAE trained on the same scans decimated to 16 lasers
(``cae2d_16.pt``, :func:`ring_weights`). Other rings run with the HDL-64E weights (:func:`ring_warning`
says so).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any

from caelo_graph.config import ProjectionConfig
from caelo_graph.errors import ConfigError

TRAINED_BEAMS = 64
#: Rings of at most this many beams take the 2D CAE trained on 16-laser rings (``cae2d_16.pt``):
#: on KITTI 00 decimated to 16 lasers it took the ATE from frame 16 from 0.043 to 0.030 m (the
#: 32-laser one moved 0.318 -> 0.314 m over frames 0-39, the XT32's 28 rows 0.087 -> 0.104 m: not shipped).
SPARSE_RING_BEAMS = 24
SPARSE_RING_CAE2D = "cae2d_16.pt"
logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SensorModel:
    """One LiDAR's ring geometry: beams, vertical field of view (deg, up > down), columns a sweep."""

    name: str
    beams: int
    fov_up_deg: float
    fov_down_deg: float
    cols: int
    note: str = ""


SENSORS: dict[str, SensorModel] = {
    s.name: s
    for s in (
        SensorModel("HDL-64E", 64, 2.0, -24.8, 1800, "KITTI's sensor; what the shipped weights were trained on"),
        SensorModel("HDL-32E", 32, 10.67, -30.67, 1800, "1.33 deg beam spacing"),
        SensorModel("VLP-16", 16, 15.0, -15.0, 1800, "2 deg beam spacing"),
        SensorModel("OS1-64", 64, 22.5, -22.5, 1024, "rev 6/7, 1024 x 10 Hz mode; 0.71 deg spacing"),
        SensorModel("OS1-128", 128, 22.5, -22.5, 1024, "rev 6/7, 1024 x 10 Hz mode; 0.35 deg spacing"),
    )
}
DEFAULT_SENSOR = "HDL-64E"


def sensor_model(name: str) -> SensorModel:
    """The preset called ``name`` (case and '-'/'_' insensitive); :class:`ConfigError` listing them
    (and ``auto``, the ring from the data)."""
    wanted = name.upper().replace("_", "-")
    for key, model in SENSORS.items():
        if key.upper() == wanted or key.upper().replace("-", "") == wanted.replace("-", ""):
            return model
    raise ConfigError(f"--sensor: unknown sensor '{name}' (known: auto, {', '.join(SENSORS)})")


def sensor_projection(name: str, base: ProjectionConfig | None = None) -> ProjectionConfig:
    """``base`` (default: :class:`ProjectionConfig`) with the ring geometry of sensor ``name``.

    The HDL-64E gives the default ring exactly (69 x 1800, crop 64 x 1792).
    """
    m = sensor_model(name)
    base = base or ProjectionConfig()
    safety = max(1, math.ceil(m.beams * 5 / 64))
    crop_cols = (m.cols - 8) // 4 * 4
    return dataclasses.replace(
        base, beams=m.beams, rows=m.beams + safety, fov_up_deg=m.fov_up_deg, fov_down_deg=m.fov_down_deg,
        cols=m.cols, crop_rows=m.beams, crop_cols=crop_cols,
    )


def projection_overrides(name: str) -> list[str]:
    """The preset as ``--set`` items (``projection.beams=32``, ...), for :func:`caelo_graph.config.load_config`,
    so that later ``--set projection.*`` items still override it."""
    p = sensor_projection(name)
    keys = ("beams", "rows", "fov_up_deg", "fov_down_deg", "cols", "crop_rows", "crop_cols")
    return [f"projection.{k}={getattr(p, k)}" for k in keys]


def ring_weights(beams: int) -> list[str]:
    """The weights a ring of ``beams`` beams takes, as ``--set`` items (before the user's):
    :data:`SPARSE_RING_CAE2D` for at most :data:`SPARSE_RING_BEAMS` beams, else none (the defaults)."""
    return [f"model.cae2d={SPARSE_RING_CAE2D}"] if beams <= SPARSE_RING_BEAMS else []


def ring_warning(cfg: ProjectionConfig) -> str | None:
    """A warning for a ring the 2D CAE was not trained for (beams or row spacing other than the
    HDL-64E's), or None."""
    ref = ProjectionConfig()
    spacing = (cfg.fov_up_deg - cfg.fov_down_deg) / (cfg.beams - 1)
    ref_spacing = (ref.fov_up_deg - ref.fov_down_deg) / (ref.beams - 1)
    if cfg.beams == TRAINED_BEAMS and abs(spacing - ref_spacing) < 1e-6 and cfg.cols == ref.cols:
        return None
    if cfg.beams <= SPARSE_RING_BEAMS:
        return (f"the ring is {cfg.beams} beams x {cfg.cols} columns ({spacing:.2f} deg rows): the 2D CAE "
                f"{SPARSE_RING_CAE2D} (KITTI scans decimated to 16 lasers) and the HDL-64E 3D CAE; for "
                "your sensor's own weights, caelo-graph train")
    return (
        f"the ring is {cfg.beams} beams x {cfg.cols} columns ({spacing:.2f} deg rows); the shipped CAE "
        f"weights were trained on HDL-64E rings only ({ref.beams} x {ref.cols}, {ref_spacing:.2f} deg rows, "
        "KITTI). Other rings run, but this project has measured no accuracy on them: check the "
        "trajectory, or train the CAEs on your data (caelo-graph train)"
    )


AUTO = "auto"
AUTO_KINDS = ("rosbag", "folder")  # inputs whose ring is inferred without --sensor (not KITTI, not simulated)


def wants_inferred_ring(sensor: str | None, dataloader: str) -> bool:
    """Whether the ring comes from the data (:mod:`caelo_graph.io.ring_geometry`): ``--sensor auto``,
    or no ``--sensor`` for a bag or a folder of scans (KITTI trees and the simulated drive keep the
    HDL-64E ring; a preset name keeps its preset)."""
    if sensor:
        return sensor.lower() == AUTO
    return dataloader in AUTO_KINDS


def infer_ring(seq: Any, args: Any) -> dict[str, Any] | None:
    """Where :func:`wants_inferred_ring`: the ring geometry of ``seq``'s first scans, put into
    ``args.ring_sets`` (the ``--set`` items of :func:`caelo_graph.commands.common.config_sets`);
    returns its :meth:`~caelo_graph.io.ring_geometry.RingGeometry.as_dict`, else None. Raises
    :class:`~caelo_graph.io.ring_geometry.NotARingError` for scans that are no ring."""
    from caelo_graph.io.datasets import dataloader_name
    from caelo_graph.io.ring_geometry import NotARingError, estimate_ring_geometry

    if not wants_inferred_ring(getattr(args, "sensor", None), dataloader_name(seq)):
        return None
    try:
        geometry = estimate_ring_geometry(iter(seq), name=seq.name)
    except NotARingError:
        if azimuth_coverage(seq) < FULL_TURN_COVERAGE:
            raise
        # A full turn of azimuth whose rows are not sharp (unordered points of a sensor with
        # per-laser calibration, as the HDL-64E): a spinning ring all the same; the default ring.
        logger.warning("%s: no sharp beam rows found; using the %s ring (pass --sensor NAME to choose)",
                       seq.name, DEFAULT_SENSOR)
        args.sensor = DEFAULT_SENSOR
        return {"preset": DEFAULT_SENSOR, "source": "default (no sharp rows in a full turn)"}
    args.sensor = AUTO
    preset = matching_preset(geometry.beams, geometry.elevations_deg[0], geometry.elevations_deg[-1])
    ring = projection_overrides(preset) if preset else geometry.projection_sets()
    args.ring_sets = ring + geometry.scale_sets() + ring_weights(geometry.beams)  # thresholds follow the scene
    return {**geometry.as_dict(), "preset": preset}


PRESET_FOV_TOLERANCE_DEG = 2.0  # an inferred ring within this of a preset's field of view is that preset


def matching_preset(beams: int, up_deg: float, down_deg: float) -> str | None:
    """The preset with ``beams`` beams whose field of view edges lie within
    :data:`PRESET_FOV_TOLERANCE_DEG` of ``up_deg`` / ``down_deg``, else None: a known sensor keeps
    its preset ring (the one its weights and defaults were made for), columns included."""
    for name, m in SENSORS.items():
        if (m.beams == beams and abs(m.fov_up_deg - up_deg) <= PRESET_FOV_TOLERANCE_DEG
                and abs(m.fov_down_deg - down_deg) <= PRESET_FOV_TOLERANCE_DEG):
            return name
    return None


FULL_TURN_COVERAGE = 0.8  # share of 1-degree azimuth bins a spinning ring's first scan fills at least


def azimuth_coverage(seq: Any) -> float:
    """The share of the 360 one-degree azimuth bins that hold points in ``seq``'s first non-empty scan."""
    import numpy as np

    for scan in seq:
        if len(scan.points):
            az = np.degrees(np.arctan2(scan.points[:, 1], scan.points[:, 0]))
            return float(len(np.unique(np.floor(az[np.isfinite(az)]).astype(int) % 360)) / 360.0)
    return 0.0
