"""Writing files so that a crash or a signal never leaves half a file, with the user's umask.

Every file the package writes goes through :func:`atomic_path`: the content goes to a temporary
file in the target's folder, which is then renamed onto the target (``os.replace``, atomic on
POSIX), or linked to it (``os.link``, which fails on an existing file) when nothing may be
replaced. ``tempfile.mkstemp`` creates files with mode 0600; the finished file gets the mode any
other new file of the user would get (``0o666 & ~umask``). A failed write (a full disk, a quota,
a name too long) is a one-line :class:`~caelo_graph.errors.OutputError` naming the file.
"""

from __future__ import annotations

import os
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from caelo_graph.errors import OutputError

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process's umask (read by setting and restoring it, under a lock)."""
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode of a new regular file under the current umask: ``0o666 & ~umask``."""
    return 0o666 & ~current_umask()


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp", replace: bool = True, what: str = ""
                ) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; when the block ends without error, the file there
    gets the umask's mode and replaces ``path`` (``replace`` false: becomes ``path``, which must
    not exist by then). On any exception (KeyboardInterrupt too) the temporary file is removed
    and ``path`` is untouched; an ``OSError`` becomes an :class:`OutputError` naming ``path``.

    ``suffix`` lets writers that pick a format by extension (matplotlib) see the right one;
    ``what`` names the file in the error ("cannot write the graph").
    """
    path = Path(path)
    tmp: Path | None = None
    try:
        # the name's head only: a long name plus the random part could exceed NAME_MAX
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name[:64]}.", suffix=suffix, dir=path.parent)
        os.close(fd)
        tmp = Path(tmp_name)
        yield tmp
        os.chmod(tmp, file_mode())
        if replace:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)
    except FileExistsError:
        raise OutputError(f"{path}: exists now (made while this ran); not replaced") from None
    except OSError as err:
        raise OutputError(f"{path}: cannot write{' ' + what if what else ''} ({err.strerror or err})") from None
    finally:
        if tmp is not None and (tmp.exists() or tmp.is_symlink()):
            tmp.unlink()


def write_text_atomic(path: str | os.PathLike, text: str, replace: bool = True, what: str = "") -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path, replace=replace, what=what) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)
