"""The results folder of a run: marked as caelo-graph's, written atomically, and never removing
or replacing anything caelo-graph did not create.

Rules (:meth:`ResultsFolder.open`, before the first frame):

- a new folder is created; an existing one is used only when it is empty, or when it is a
  caelo-graph result (it holds :data:`MARKER`) and ``overwrite`` is given;
- a folder equal to, or above, one of the run's inputs is refused;
- a file, an unwritable folder, or a folder another run is writing into (``flock`` on
  :data:`LOCK`) is refused;
- the default folder ``results/<name>_<YYYYmmdd_HHMMSS>`` is reserved by ``mkdir`` when the run
  starts, with ``_2``, ``_3``, ... when another run took the name in the same second.

Outputs are written into a hidden staging folder inside the results folder and moved into place
one by one (``os.replace``) by :meth:`ResultsFolder.commit`, which then writes the marker: a
listing of the files it wrote. With ``overwrite`` only the files of the previous marker are
replaced or removed; anything else in the folder stays. The ``latest`` link beside default
folders is replaced only when it is a link that caelo-graph made.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import shutil
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

from caelo_graph.errors import OutputError
from caelo_graph.io.files import write_text_atomic

log = logging.getLogger(__name__)

MARKER = ".caelo-graph-run.json"
LOCK = ".caelo-graph.lock"
STAGING_PREFIX = ".caelo-graph-partial-"
LATEST = "latest"
DEFAULT_BASE = Path("results")


def read_marker(folder: Path) -> dict[str, Any] | None:
    """The marker of a caelo-graph result folder, or None when ``folder`` is not one."""
    f = Path(folder) / MARKER
    if not f.is_file():
        return None
    try:
        data = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("tool") == "caelo-graph" else None


def _is_infrastructure(entry: Path) -> bool:
    """caelo-graph's own bookkeeping: the lock file and staging folders left by a killed run."""
    return entry.name == LOCK or entry.name.startswith(STAGING_PREFIX)


def _contains(outer: Path, inner: Path) -> bool:
    return inner == outer or outer in inner.parents


def _check_inputs(out: Path, inputs: list[Path]) -> None:
    """Refuse an output folder that is one of the inputs or lies above one."""
    here = out.expanduser().resolve()
    for inp in inputs:
        p = Path(inp).expanduser()
        if p.exists() and _contains(here, p.resolve()):
            raise OutputError(
                f"--out {out}: is an input of this run or a folder above one ({inp}); "
                "give a folder outside the data"
            )


@dataclass
class ResultsFolder:
    """One run's output folder, opened (checked, created, locked) before the run starts."""

    path: Path
    created: bool  # this run made the folder
    is_default: bool  # under results/, with a 'latest' link
    previous: dict[str, Any] | None  # marker of the result being overwritten
    _lock_fd: int = -1
    _staging: Path | None = field(default=None, repr=False)

    # -- opening ---------------------------------------------------------------------------------
    @classmethod
    def open(
        cls,
        out: str | os.PathLike | None,
        name: str,
        inputs: list[Path] = (),  # type: ignore[assignment]
        overwrite: bool = False,
        base: Path = DEFAULT_BASE,
    ) -> ResultsFolder:
        """Check and reserve the output folder; raises :class:`OutputError` with one line.

        out: the folder the user gave, or None for ``base/<name>_<timestamp>``.
        inputs: files and folders the run reads (data, config, weights): the folder may not be
            one of them or above one.
        """
        if out is None:
            path = cls._reserve_default(Path(base), name)
            folder = cls(path, created=True, is_default=True, previous=None)
        else:
            _check_inputs(Path(out), inputs)
            folder = cls._open_given(Path(out), overwrite)
        try:
            folder._lock()
        except BaseException:
            folder.abandon()
            raise
        return folder

    @staticmethod
    def _reserve_default(base: Path, name: str) -> Path:
        stamp = datetime.now().strftime("%Y%m%d_%H%M%S")
        try:
            base.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise OutputError(f"{base}: cannot create the results folder ({err.strerror or err})") from None
        for k in range(1, 1000):
            path = base / (f"{name}_{stamp}" if k == 1 else f"{name}_{stamp}_{k}")
            try:
                path.mkdir()
                return path
            except FileExistsError:
                continue
            except OSError as err:
                raise OutputError(f"{path}: cannot create the output folder ({err.strerror or err})") from None
        raise OutputError(f"{base}: no free name for {name}_{stamp}")

    @classmethod
    def _open_given(cls, out: Path, overwrite: bool) -> ResultsFolder:
        path = Path(os.path.abspath(out.expanduser()))
        if path.is_symlink():
            path = path.resolve()
        if path.exists() and not path.is_dir():
            raise OutputError(f"--out {out}: is a file, not a folder")
        if not path.exists():
            try:
                path.mkdir(parents=True)
            except OSError as err:
                raise OutputError(f"--out {out}: cannot create the folder ({err.strerror or err})") from None
            return cls(path, created=True, is_default=False, previous=None)
        try:
            entries = [e for e in path.iterdir() if not _is_infrastructure(e)]
        except OSError as err:
            raise OutputError(f"--out {out}: cannot read the folder ({err.strerror or err})") from None
        marker = read_marker(path)
        entries = [e for e in entries if e.name != MARKER]
        if marker is None and entries:
            raise OutputError(
                f"--out {out}: the folder exists and holds files caelo-graph did not write; "
                "give a new or empty folder"
            )
        if marker is not None and not overwrite:
            raise OutputError(
                f"--out {out}: holds an earlier caelo-graph result; pass --overwrite to replace it, "
                "or give another folder"
            )
        return cls(path, created=False, is_default=False, previous=marker)

    def _lock(self) -> None:
        lock = self.path / LOCK
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as err:
            raise OutputError(f"--out {self.path}: cannot write there ({err.strerror or err})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise OutputError(f"--out {self.path}: another caelo-graph run is writing into it") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd
        if not os.access(self.path, os.W_OK | os.X_OK):
            raise OutputError(f"--out {self.path}: the folder is not writable")
        # Staging folders of killed runs are ours, and the lock says nobody uses them now.
        for stale in self.path.glob(f"{STAGING_PREFIX}*"):
            shutil.rmtree(stale, ignore_errors=True)

    # -- writing ---------------------------------------------------------------------------------
    def staging(self) -> Path:
        """A hidden folder inside the results folder for this run's outputs until :meth:`commit`."""
        if self._staging is None:
            self._staging = self.path / f"{STAGING_PREFIX}{os.getpid()}"
            self._staging.mkdir()
        return self._staging

    def commit(self, state: Literal["complete", "interrupted"], info: dict[str, Any] | None = None) -> list[str]:
        """Move the staged files into the folder, remove the previous result's files that this run
        did not write again, write the marker, update ``latest``. Returns the file names."""
        if self._staging is None:
            raise OutputError(f"{self.path}: nothing was staged")
        names = sorted(p.name for p in self._staging.iterdir())
        for n in names:
            os.replace(self._staging / n, self.path / n)
        for old in (self.previous or {}).get("files", []):
            if old not in names and "/" not in old and (self.path / old).is_file():
                (self.path / old).unlink()
        marker = {
            "tool": "caelo-graph",
            "state": state,
            "files": names,
            "written": datetime.now().isoformat(timespec="seconds"),
            **(info or {}),
        }
        write_text_atomic(self.path / MARKER, json.dumps(marker, indent=2) + "\n")
        self._staging.rmdir()
        self._staging = None
        if self.is_default:
            self._update_latest()
        self.close()
        return names

    def _update_latest(self) -> None:
        latest = self.path.parent / LATEST
        if latest.is_symlink() or latest.exists():
            target = os.readlink(latest) if latest.is_symlink() else None
            ours = target is not None and "/" not in target and (
                not (latest.parent / target).exists() or read_marker(latest.parent / target) is not None
            )
            if not ours:
                log.warning("%s is not a link caelo-graph made: left as it is", latest)
                return
        tmp = latest.with_name(f".{LATEST}.{os.getpid()}.tmp")
        try:
            if tmp.is_symlink():
                tmp.unlink()
            tmp.symlink_to(self.path.name)
            os.replace(tmp, latest)
        except OSError as err:
            log.warning("%s: could not update the link (%s)", latest, err.strerror or err)

    def close(self) -> None:
        if self._lock_fd >= 0:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = -1

    def abandon(self) -> None:
        """The run wrote nothing: remove the staging folder, and the folder itself if this run made it."""
        if self._staging is not None:
            shutil.rmtree(self._staging, ignore_errors=True)
            self._staging = None
        self.close()
        if self.created and self.path.is_dir():
            left = [e for e in self.path.iterdir() if e.name != LOCK]
            if not left:
                (self.path / LOCK).unlink(missing_ok=True)
                try:
                    self.path.rmdir()
                except OSError:
                    pass
