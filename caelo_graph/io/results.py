"""The results folder of a run: marked as caelo-graph's, written atomically, and never removing
or replacing anything caelo-graph did not create.

Rules (:meth:`ResultsFolder.open`, before the first frame):

- a new folder is created (``os.mkdir``); an existing one is used only when it is empty, or
  when it is a caelo-graph result (it holds :data:`MARKER`) and ``overwrite`` is given; these
  checks are made under the lock (``flock`` on :data:`LOCK`), so of several runs opening one
  folder at once exactly one wins, and a loser removes nothing it did not create;
- no output lies inside the data (:func:`check_outside_data`), nor equals or contains an input;
- a marker lists plain file names, each one the run writes; any other marker is refused;
- a file, an unwritable folder, or a folder another run is writing into is refused;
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
from collections.abc import Collection, Iterable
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


def resolved_place(path: str | os.PathLike, option: str) -> Path:
    """``path`` made absolute with every link followed; a link loop or an impossible name (too
    long, ...) is a one-line :class:`OutputError` naming ``option``."""
    try:
        return Path(path).expanduser().resolve()
    except RuntimeError:  # Python < 3.13 reports a link loop so
        raise OutputError(f"{option} {path}: a loop of symbolic links") from None
    except OSError as err:
        raise OutputError(f"{option} {path}: {err.strerror or err}") from None


def data_folders(data: Iterable[str | os.PathLike]) -> list[Path]:
    """The folders no output may enter: each data input that is a folder (a sequence folder, a
    folder of scans, a ROS 2 bag), else the folder holding it (a KITTI root's ``poses/``, a
    ROS 1 ``.bag``'s folder)."""
    out = []
    for p in data:
        p = Path(p).expanduser()
        out.append((p if p.is_dir() else p.parent).resolve())
    return out


def check_outside_data(
    out: str | os.PathLike, data: Iterable[str | os.PathLike], others: Iterable[str | os.PathLike] = (),
    option: str = "--out",
) -> Path:
    """The rule every writer follows for the place it writes (a results folder, a ``--json`` or
    ``--viz`` file, a training folder): ``out`` may not lie inside the folder of a data input
    (:func:`data_folders`), nor be, or lie above, any input (``data`` and ``others``: config,
    weights). Links are followed. Returns ``out`` resolved; raises a one-line :class:`OutputError`.
    """
    here = resolved_place(out, option)
    for folder in data_folders(data):
        if _contains(folder, here):
            raise OutputError(f"{option} {out}: is inside the data of this run ({folder}); "
                              "write outside the data's folders")
    for inp in [*data, *others]:
        p = Path(inp).expanduser()
        if (p.exists() or p.is_symlink()) and _contains(here, resolved_place(p, "input")):
            raise OutputError(
                f"{option} {out}: is an input of this run or a folder above one ({inp}); "
                "give a folder outside the data"
            )
    return here


def check_output_file(
    path: str | os.PathLike, option: str, overwrite: bool = False,
    data: Iterable[str | os.PathLike] = (), others: Iterable[str | os.PathLike] = (),
) -> Path:
    """A file a command will write (``--json``, ``--viz``): outside the data
    (:func:`check_outside_data`), never an input, not a folder, in a writable folder that exists,
    and new unless ``overwrite``. Returns the path as given; raises a one-line :class:`OutputError`."""
    path = Path(path).expanduser()
    check_outside_data(path, data, others, option)
    try:
        os.lstat(path)
        exists = True
    except FileNotFoundError:
        exists = False
    except OSError as err:
        raise OutputError(f"{option} {path}: {err.strerror or err}") from None
    if path.is_dir():
        raise OutputError(f"{option} {path}: is a folder; give a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise OutputError(f"{option} {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{option} {path}: not writable")
    if exists and not overwrite:
        raise OutputError(f"{option} {path}: exists; pass --overwrite to replace it, or give a new name")
    return path


def check_marker_files(marker: dict[str, Any], writes: Collection[str] | None, where: str) -> list[str]:
    """The file names a marker lists, when each is a plain name inside the folder (no ``/``, not
    ``.`` or ``..``, not caelo-graph's bookkeeping) and, given ``writes``, one the run writes;
    else a one-line :class:`OutputError`: the folder is then left as it is."""
    files = marker.get("files", [])
    if not isinstance(files, list):
        raise OutputError(f"{where}: its marker {MARKER} has no list of files; the folder is left as it is")
    for name in files:
        plain = (isinstance(name, str) and name not in ("", ".", "..") and "/" not in name and "\\" not in name
                 and "\0" not in name and name != MARKER and not _is_infrastructure(Path(name)))
        if not plain or (writes is not None and name not in writes):
            raise OutputError(f"{where}: its marker lists {name!r}, which is not a file this run writes; "
                              f"the folder is left as it is (remove {MARKER} or give another folder)")
    return list(files)


@dataclass
class ResultsFolder:
    """One run's output folder, opened (checked, created, locked) before the run starts."""

    path: Path
    created: bool  # this run made the folder
    is_default: bool  # under results/, with a 'latest' link
    previous: dict[str, Any] | None  # marker of the result being overwritten
    _lock_fd: int = -1
    _made_lock: bool = False  # this run made the lock file (with O_EXCL)
    _staging: Path | None = field(default=None, repr=False)

    # -- opening ---------------------------------------------------------------------------------
    @classmethod
    def open(
        cls,
        out: str | os.PathLike | None,
        name: str,
        inputs: Iterable[str | os.PathLike] = (),
        overwrite: bool = False,
        base: Path = DEFAULT_BASE,
        data: Iterable[str | os.PathLike] = (),
        writes: Collection[str] | None = None,
    ) -> ResultsFolder:
        """Check and reserve the output folder; raises :class:`OutputError` with one line.

        out: the folder the user gave, or None for ``base/<name>_<timestamp>``.
        data: the data the run reads (a sequence folder, a pose file, a folder of scans, a bag):
            no output inside their folders (:func:`check_outside_data`).
        inputs: other files the run reads (config, weights): the folder may not be one or above one.
        writes: the file names the run may write; an earlier marker listing anything else is
            refused (None: any plain name).
        """
        data, inputs = list(data), list(inputs)
        check_outside_data(Path(base) / name if out is None else Path(out), data, inputs)
        if out is None:
            folder = cls(cls._reserve_default(Path(base), name), created=True, is_default=True, previous=None)
        else:
            folder = cls._make_given(Path(out))
        try:
            folder._lock()
            if not folder.is_default:  # under the lock: no other run changes the folder meanwhile
                folder.previous = folder._check_contents(out, overwrite, writes)  # type: ignore[arg-type]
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
    def _make_given(cls, out: Path) -> ResultsFolder:
        """The folder ``out`` (a link: its target), made here when it is new (``os.mkdir``: of
        several runs making it at once, one makes it and the others find it)."""
        path = resolved_place(out, "--out")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.mkdir()
            return cls(path, created=True, is_default=False, previous=None)
        except FileExistsError:
            if not path.is_dir():
                raise OutputError(f"--out {out}: is a file, not a folder") from None
        except OSError as err:
            raise OutputError(f"--out {out}: cannot create the folder ({err.strerror or err})") from None
        return cls(path, created=False, is_default=False, previous=None)

    def _check_contents(self, out: str | os.PathLike, overwrite: bool,
                        writes: Collection[str] | None) -> dict[str, Any] | None:
        """The earlier result's marker when the folder may be written; else a one-line refusal."""
        try:
            entries = [e for e in self.path.iterdir() if not _is_infrastructure(e) and e.name != MARKER]
        except OSError as err:
            raise OutputError(f"--out {out}: cannot read the folder ({err.strerror or err})") from None
        marker = read_marker(self.path)
        if marker is None and (entries or (self.path / MARKER).exists()):
            raise OutputError(
                f"--out {out}: the folder exists and holds files caelo-graph did not write; "
                "give a new or empty folder"
            )
        if marker is not None and not overwrite:
            raise OutputError(
                f"--out {out}: holds an earlier caelo-graph result; pass --overwrite to replace it, "
                "or give another folder"
            )
        if marker is not None:
            check_marker_files(marker, writes, f"--out {out}")
        return marker

    def _lock(self) -> None:
        """``flock`` the lock file. Only the run holding it removes it (with the empty folder that
        run made, before it lets go), so a lock taken on a file removed meanwhile is found by its
        inode and taken again on the file now there."""
        lock = self.path / LOCK
        for _ in range(100):
            try:
                made = True
                try:
                    fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o666)
                except FileExistsError:
                    made = False
                    fd = os.open(lock, os.O_RDWR)
            except FileNotFoundError:
                continue  # removed between the two opens: make it again
            except OSError as err:
                raise OutputError(f"--out {self.path}: cannot write there ({err.strerror or err})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise OutputError(f"--out {self.path}: another caelo-graph run is writing into it") from None
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(lock))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        else:
            raise OutputError(f"--out {self.path}: another caelo-graph run keeps replacing its lock")
        self._lock_fd, self._made_lock = fd, made
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        if not os.access(self.path, os.W_OK | os.X_OK):
            raise OutputError(f"--out {self.path}: the folder is not writable")
        # Staging folders of killed runs are ours, and the lock says nobody uses them now.
        for stale in self.path.glob(f"{STAGING_PREFIX}*"):
            shutil.rmtree(stale, ignore_errors=True)

    # -- writing ---------------------------------------------------------------------------------
    def staging(self) -> Path:
        """A hidden folder inside the results folder for this run's outputs until :meth:`commit`."""
        if self._staging is None:
            staging = self.path / f"{STAGING_PREFIX}{os.getpid()}"
            try:
                staging.mkdir()
            except OSError as err:
                raise OutputError(f"{self.path}: cannot stage the results there ({err.strerror or err})") from None
            self._staging = staging
        return self._staging

    def commit(self, state: Literal["complete", "interrupted", "partial"],
               info: dict[str, Any] | None = None) -> list[str]:
        """Move the staged files into the folder, remove the previous result's files that this run
        did not write again (names :meth:`open` checked), write the marker, update ``latest``.
        Returns the file names. ``partial``: some outputs could not be written (a full disk)."""
        if self._staging is None:
            raise OutputError(f"{self.path}: nothing was staged")
        names = sorted(p.name for p in self._staging.iterdir())
        for n in names:
            os.replace(self._staging / n, self.path / n)
        for old in (self.previous or {}).get("files", []):
            stale = self.path / old
            if old not in names and (stale.is_symlink() or stale.is_file()):
                stale.unlink()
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
        """The run wrote nothing: remove its staging folder and, while it holds the lock, the
        lock file if it made it and the folder if it made it and it is now empty, before letting
        the lock go. A run that lost the lock removes nothing."""
        if self._staging is not None:
            shutil.rmtree(self._staging, ignore_errors=True)
            self._staging = None
        if self._lock_fd >= 0 and self.path.is_dir():
            empty = not [e for e in self.path.iterdir() if e.name != LOCK]
            if self._made_lock or (self.created and empty):
                (self.path / LOCK).unlink(missing_ok=True)
            if self.created and empty:
                try:
                    self.path.rmdir()
                except OSError:
                    pass
        self.close()
