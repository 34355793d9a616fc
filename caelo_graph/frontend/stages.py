"""The front-end stages built from the config: the one place that turns ``cfg.model`` and the
stage sections into a :class:`~caelo_graph.frontend.detection.Detector` and a
:class:`~caelo_graph.frontend.description.Describer` (used by the odometry, ``match`` and the scripts)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from caelo_graph.config import PipelineConfig

if TYPE_CHECKING:
    from caelo_graph.frontend.description import Describer
    from caelo_graph.frontend.detection import Detector


def build_detector(cfg: PipelineConfig) -> Detector:
    """The 2D CAE interest-point detector (eq. 3-5) with ``cfg.model.cae2d``'s weights (on the CPU
    their response layer in numpy, :func:`~caelo_graph.frontend.detection.response_model`)."""
    from caelo_graph.frontend.detection import Detector, default_model, response_model

    dev = cfg.model.device
    model = default_model(dev) if cfg.model.cae2d == "cae2d.pt" else response_model(cfg.model.cae2d, dev)
    return Detector(model, cfg.detection, cfg.projection, device=dev, batch_size=1)


def build_describer(cfg: PipelineConfig) -> Describer:
    """The 3D describer (section 3.3) with ``cfg.model.cae3d``'s encoder: the Table 2 encoder or the
    distilled one, by the file's ``arch`` (a shipped file is loaded once a process; the distilled
    one on the CPU in numpy, :func:`~caelo_graph.frontend.description.encoder3d_model`)."""
    from caelo_graph.frontend.description import Describer, encoder3d_model, shipped_encoder
    from caelo_graph.models.weights_files import SHIPPED

    dev = cfg.model.device
    name = cfg.model.cae3d
    model = shipped_encoder(name, dev) if name in SHIPPED else encoder3d_model(name, dev)
    return Describer(model, cfg.description, dev, cfg.description.patch_layout, cfg.description.max_voxels or None)
