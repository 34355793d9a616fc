"""The one compile decorator of the kernels, and the switch that says whether they run."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable
from types import ModuleType
from typing import Any

try:
    import numba as nb
except ImportError:  # a runtime dependency, but the numpy paths must run without it
    nb = None

logger = logging.getLogger(__name__)

#: Environment switch: ``CAELO_GRAPH_NUMBA=0`` makes :func:`load` return None (the numpy / torch
#: paths run instead), for comparisons and for machines where numba misbehaves.
ENV_SWITCH = "CAELO_GRAPH_NUMBA"


def kernel(fn: Callable[..., Any], *, fma: bool = False) -> Callable[..., Any]:
    """``numba.njit(nogil=True, cache=True)``: GIL-free (front-end threads run kernels at once), the
    machine code cached beside the module or in numba's user cache; compiled in every process
    instead where no cache folder can be written. Without numba: ``fn`` (never called).

    fma: let LLVM fuse multiply-adds (``fastmath={"contract"}``; NaN and inf kept as IEEE has
    them), for a kernel that has no numpy path's bits to keep (~1.3x on the deskew loop)."""
    if nb is None:
        return fn
    opts: dict[str, Any] = {"nogil": True, **({"fastmath": {"contract"}} if fma else {})}
    try:
        return nb.njit(cache=True, **opts)(fn)
    except RuntimeError as exc:  # "cannot cache function ...: no locator available"
        logger.debug("numba cache unavailable for %s (%s): compiling per process", fn.__name__, exc)
        return nb.njit(**opts)(fn)


def enabled() -> bool:
    """Whether the kernels run by default: numba is importable and ``CAELO_GRAPH_NUMBA`` is not
    ``0`` / ``false`` / ``no`` / ``off``."""
    flag = os.environ.get(ENV_SWITCH, "1").strip().lower()
    return nb is not None and flag not in ("0", "false", "no", "off")


def load(use: bool | None = None) -> ModuleType | None:
    """The kernels package where the kernels should run, else None (the caller takes its numpy path).

    use: None: where :func:`enabled`; False: never; True: always (a
    :class:`~caelo_graph.errors.ConfigError` without numba).
    """
    if use is False:
        return None
    if use is None and not enabled():
        return None
    if nb is None:
        from caelo_graph.errors import ConfigError

        raise ConfigError("the numba kernels were requested but numba is not installed "
                          "(pip install 'numba>=0.60')")
    return sys.modules[__name__.rpartition(".")[0]]
