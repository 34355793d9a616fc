"""Surface normals of the keyframe ICP's target clouds: Open3D's ``estimate_normals``, compiled.

The compiled path (:func:`caelo_graph.kernels.normals.normals` over a
:func:`~caelo_graph.kernels.kdtree.kd_build` tree) reproduces Open3D's hybrid search, covariance
and closed-form eigenvector operation by operation, so the normals are Open3D's bit for bit, without
importing Open3D (docs/design/normals.md says what is reproduced and where it can differ).
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from caelo_graph.frontend.kdtree import KD_LEAF
from caelo_graph.frontend.voxels import open3d_cloud

#: Neighbourhood of the target normals: radius (m) and neighbour cap.
NORMAL_RADIUS_M = 1.0
NORMAL_MAX_NN = 20


def estimate_normals(points: np.ndarray, radius_m: float, kernels: ModuleType | None = None) -> np.ndarray:
    """(G, 3) unit normals (PCA on <= :data:`NORMAL_MAX_NN` neighbours within ``radius_m``) of
    (G, 3) float64 ``points``, oriented to +z.

    kernels: the compute path: the kernels package runs :func:`caelo_graph.kernels.normals`; None
    Open3D's ``estimate_normals(KDTreeSearchParamHybrid(radius_m, NORMAL_MAX_NN))``, which it
    reproduces.
    """
    if kernels is not None:
        pts = np.require(points, np.float64, ["C"])
        if len(pts) == 0:
            return np.zeros((0, 3))
        n = kernels.normals(*kernels.kd_build(pts, KD_LEAF), KD_LEAF, float(radius_m), NORMAL_MAX_NN)
    else:
        import open3d as o3d

        pc = open3d_cloud(points)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius_m), max_nn=NORMAL_MAX_NN))
        n = np.asarray(pc.normals, dtype=np.float64)
    n[n[:, 2] < 0] *= -1.0
    return n
