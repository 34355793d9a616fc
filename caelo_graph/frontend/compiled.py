"""Which path a front-end stage takes: the compiled kernels (:mod:`caelo_graph.kernels`) or numpy."""

from __future__ import annotations

import sys
from types import ModuleType

KERNELS = "caelo_graph.kernels"


def kernels_for(use_numba: bool | None, *, if_loaded: bool = False) -> ModuleType | None:
    """The kernels package where the compiled path runs, else None (the caller takes numpy).

    use_numba: False: None, without importing numba; None: where numba is installed and
    ``CAELO_GRAPH_NUMBA`` is not 0 (:func:`caelo_graph.kernels.load`), and with ``if_loaded`` only
    once some stage has imported the kernels (so that this call never pays numba's import);
    True: always (ConfigError without numba).
    """
    if use_numba is False or (use_numba is None and if_loaded and KERNELS not in sys.modules):
        return None
    from caelo_graph.kernels import load

    return load(use_numba)
