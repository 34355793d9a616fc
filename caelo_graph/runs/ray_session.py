"""Ray for the batch commands (``odom``/``match`` with several sequences, ``train --ray``): the
session, and one Ray task per item with the driver told of frames, failures and stops.

- ``"local"``: a Ray on this machine only. Ray's one-machine mode (its switch
  ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``) with the node address 127.0.0.1 puts the GCS, the
  raylet, the object manager, the agents, the driver and every worker on the loopback interface;
  no dashboard. It is shut down when the command ends, however it ends (:func:`ray_session`);
  Ray's own child processes die with the driver when it is killed outright.
- any other address (``"auto"``, ``"host:port"``, ``"ray://host:10001"``): that cluster, as given;
  what it exposes is the cluster's configuration. A failure to connect is one line.

:func:`ray_map` runs ``fn(item)`` as one Ray task per item. Every item gets exactly one result:
its own, ``failed(item, error)`` for a worker that raised (any exception), or ``failed(item,
NOT_RUN)`` for one not started when a stop came. A *linked* task gets a :class:`TaskLink`:
``link.frame(i)`` tells the driver (``on_frame``) and learns whether a stop was asked, so a
running task stops a frame or two later and writes what it has done.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

from caelo_graph.errors import ConfigError

NOT_RUN = "not run: the batch was stopped"
LOOPBACK = "127.0.0.1"
ONE_MACHINE_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
R = TypeVar("R")


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray needs Ray: pip install 'caelo-graph[ray]' (or pip install 'ray[data,train]>=2.9')") from None
    return ray


def _init_local(ray: Any) -> None:
    """``ray.init`` of a one-machine Ray whose every server listens on 127.0.0.1 only."""
    from ray._private import ray_constants

    before = os.environ.get(ONE_MACHINE_SWITCH), ray_constants.ENABLE_RAY_CLUSTER
    os.environ[ONE_MACHINE_SWITCH] = "0"  # read by Ray's child processes
    ray_constants.ENABLE_RAY_CLUSTER = False  # read by this process (Ray may be imported already)
    try:
        ray.init(num_cpus=os.cpu_count() or 1, _node_ip_address=LOOPBACK, include_dashboard=False,
                 dashboard_host=LOOPBACK, log_to_driver=False, configure_logging=False)
    finally:
        if before[0] is None:
            os.environ.pop(ONE_MACHINE_SWITCH, None)
        else:
            os.environ[ONE_MACHINE_SWITCH] = before[0]
        ray_constants.ENABLE_RAY_CLUSTER = before[1]


def start_ray(address: str) -> Any:
    """The ``ray`` module, connected: a local loopback-only Ray (``"local"``) or the cluster at
    ``address``; an already connected session is reused. One-line :class:`ConfigError` when Ray is
    not installed or the cluster cannot be reached. A SIGTERM handler of the caller's (the batch's
    graceful stop) is kept: ``ray.init`` installs its own."""
    ray = _import_ray()
    if ray.is_initialized():
        return ray
    main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM) if main else None
    try:
        if address == "local":
            _init_local(ray)
        else:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
    except (ConnectionError, ValueError, RuntimeError, TimeoutError) as err:
        first = (str(err).strip().splitlines() or [""])[0]
        raise ConfigError(f"--ray {address}: cannot start or reach Ray ({type(err).__name__}: {first}); "
                          "give 'local', 'auto' (a cluster started with 'ray start') or ray://HOST:PORT") from None
    finally:
        if main and callable(previous):
            signal.signal(signal.SIGTERM, previous)
    return ray


@contextmanager
def ray_session(address: str) -> Iterator[Any]:
    """:func:`start_ray` for the ``with`` block; a session started here is shut down at its end,
    on every way out (return, error, Ctrl-C, SIGTERM)."""
    started = not ("ray" in sys.modules and sys.modules["ray"].is_initialized())
    ray = start_ray(address)
    try:
        yield ray
    finally:
        if started and ray.is_initialized():
            ray.shutdown()


class _Board:
    """The Ray actor between the driver and the tasks: who started, frames reported, the stop flag."""

    def __init__(self) -> None:
        self.stop = False
        self.started: set[int] = set()
        self.frames: list[tuple[int, int]] = []

    def start(self, key: int) -> None:
        self.started.add(key)

    def frame(self, key: int, index: int) -> bool:
        self.frames.append((key, index))
        return self.stop

    def request_stop(self) -> list[int]:
        """Set the flag; the tasks started so far."""
        self.stop = True
        return sorted(self.started)

    def take_frames(self) -> list[tuple[int, int]]:
        out, self.frames = self.frames, []
        return out


class TaskLink:
    """A linked task's line to the driver (see the module docstring). A task never waits on the
    board: one blocked in ``ray.get`` lends its CPUs to the tasks queued behind it, which would
    then run beside it. Each frame is sent without waiting; the answer to the previous one (the
    stop flag) is read when it has come."""

    def __init__(self, board: Any, key: int) -> None:
        self.board, self.key, self.stopped = board, key, False
        self._last: Any = None

    def frame(self, index: int) -> None:
        import ray

        if self._last is not None and ray.wait([self._last], timeout=0)[0]:
            self.stopped = self.stopped or bool(ray.get(self._last))
        self._last = self.board.frame.remote(self.key, index)

    def should_stop(self) -> bool:
        return self.stopped


def _call(fn: Callable[..., Any], item: Any, board: Any, key: int, linked: bool) -> Any:
    """The Ray task: tells the board it started, then ``fn``'s result."""
    board.start.remote(key)
    return fn(item, TaskLink(board, key)) if linked else fn(item)


def worker_error(err: BaseException) -> str:
    """A Ray task's exception as one line: the worker's own exception, not Ray's wrapper."""
    cause = getattr(err, "cause", None)
    shown = cause if isinstance(cause, BaseException) else err
    return f"{type(shown).__name__}: {(str(shown).strip().splitlines() or [''])[0]}"


def ray_map(
    fn: Callable[..., R],
    items: list[Any],
    ray_address: str,
    failed: Callable[[Any, str], R],
    cpus_per_task: int = 2,
    on_done: Callable[[R], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    on_frame: Callable[[Any, int], None] | None = None,
    linked: bool = False,
) -> list[R]:
    """``fn(item)`` (``fn(item, link)`` when ``linked``) for every item as one Ray task each; one
    result per item, in item order (see the module docstring). ``on_done`` is called as each ends,
    in completion order; ``on_frame(item, index)`` as the driver learns of a linked task's frame.
    Once ``should_stop()`` is true, tasks not started give ``failed(item, NOT_RUN)``, linked running
    tasks finish with their frames so far (a frame or two after the stop), other running tasks are
    cancelled (``NOT_RUN`` too)."""
    with ray_session(ray_address) as ray:
        board = ray.remote(num_cpus=0)(_Board).remote()
        remote = ray.remote(num_cpus=min(cpus_per_task, os.cpu_count() or 1))(_call)
        refs = {remote.remote(fn, item, board, k, linked): k for k, item in enumerate(items)}
        out: list[Any] = [None] * len(items)
        got = [False] * len(items)
        pending, stopping = list(refs), False

        def report_frames() -> None:
            if on_frame is not None:
                for k, index in ray.get(board.take_frames.remote()):
                    on_frame(items[k], index)

        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=0.25)
            report_frames()
            if should_stop() and not stopping:
                stopping = True
                started = set(ray.get(board.request_stop.remote()))
                for ref in pending:
                    if not linked or refs[ref] not in started:
                        ray.cancel(ref)
            for ref in done:
                k = refs[ref]
                try:
                    r = ray.get(ref)
                except ray.exceptions.TaskCancelledError:
                    r = failed(items[k], NOT_RUN)
                except Exception as err:  # noqa: BLE001 - a worker's error fails that item only
                    r = failed(items[k], worker_error(err))
                out[k], got[k] = r, True
                if on_done:
                    on_done(r)
        report_frames()
    missing = [k for k, g in enumerate(got) if not g]
    if missing:  # cannot happen: every reference was waited for
        raise RuntimeError(f"ray_map: no result for items {missing}")
    return out
