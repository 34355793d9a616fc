"""The compute path of the front end: the compiled kernels (:mod:`caelo_graph.kernels`) or numpy.

The path is chosen once, when a stage is built (:func:`select`), and the stage hands the kernels
package (or None: the numpy / torch / Open3D paths) to the functions it calls as ``kernels=``. Only
the entry points whose callers hold no stage have a named default: the ICP's ``"auto"``
(:func:`select`), the ground points' and KITTI's vertical correction's ``"loaded"`` (:func:`loaded`).
"""

from __future__ import annotations

import importlib.util
import os
import sys
from dataclasses import dataclass
from types import ModuleType

KERNELS = "caelo_graph.kernels"
#: ``CAELO_GRAPH_NUMBA=0`` (or false / no / off): the numpy paths run, for machines where numba
#: misbehaves and for comparisons (``caelo_graph.kernels.ENV_SWITCH``, read here without numba).
ENV_SWITCH = "CAELO_GRAPH_NUMBA"


@dataclass(frozen=True)
class ComputePath:
    """How a stage computes, chosen once by :func:`select`.

    compiled: the numba kernels run; else the numpy / torch / Open3D paths (the same results).
    first_scan_numpy: the stage's first scan takes numpy, so that a one-scan run never pays
    numba's start-up (its import and its first calls, ~0.6 s; docs/design/kernels.md).
    """

    compiled: bool
    first_scan_numpy: bool = False

    def kernels(self, first_scan: bool = False) -> ModuleType | None:
        """The kernels package for a call (importing numba the first time), or None for numpy."""
        if not self.compiled or (first_scan and self.first_scan_numpy):
            return None
        from caelo_graph import kernels

        if kernels.nb is None and self.first_scan_numpy:  # numba found, but its import failed
            return None
        return kernels.load(True)  # (the environment was read by select)


NUMPY = ComputePath(False)


def select(use_numba: bool | None = None) -> ComputePath:
    """The compute path of a stage being built, decided without importing numba.

    use_numba: False: numpy; True: the kernels (ConfigError where numba is not installed); None:
    the kernels where numba is installed and :data:`ENV_SWITCH` is not 0, from the second scan.
    """
    if use_numba is False:
        return NUMPY
    if use_numba:
        if importlib.util.find_spec("numba") is None:
            from caelo_graph.errors import ConfigError

            raise ConfigError("the numba kernels were requested but numba is not installed "
                              "(pip install 'numba>=0.60')")
        return ComputePath(True)
    flag = os.environ.get(ENV_SWITCH, "1").strip().lower()
    return ComputePath(flag not in ("0", "false", "no", "off") and importlib.util.find_spec("numba") is not None,
                       first_scan_numpy=True)


def loaded() -> ModuleType | None:
    """The kernels where a stage has already loaded them, else None (never imports numba): the path
    of the steps whose callers hold no stage (ground points, KITTI's vertical correction)."""
    if KERNELS not in sys.modules:
        return None
    from caelo_graph.kernels import load

    return load(None)
