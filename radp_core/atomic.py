"""Crash-safe file output: every file or folder radp replaces is written beside its target and renamed.

- :func:`write_bytes` / :func:`write_text`: a temporary file in the target's folder, flushed and fsynced, then
  ``os.replace``-d over the target. A reader sees the old file or the new one, never a mix or a truncation. The
  new file gets the old file's permission bits, or ``0o666 & ~umask`` for a new file (what ``open(..., "w")``
  gives), never ``mkstemp``'s 0600.
- :func:`replace_dir`: a context manager yielding a fresh sibling folder to write into; on a clean exit the
  folder takes the target's place (the old one is renamed aside first, then removed), on an exception it is
  deleted and the target is untouched. A crash between the two renames leaves no target and the complete old
  folder at ``<target>.old-<pid>``; :func:`interrupted_replacement` finds it so a loader can say so.

Leftovers of writers that were killed (temporary files and folders, an old folder set aside) carry the writer's
pid in their name; the next successful write of the same target removes those whose process is gone.

Fault injection (tests only): with ``RADP_FAULT=<point>`` or ``RADP_FAULT=<point>:<n>`` in the environment the
process kills itself with SIGKILL the n-th time (default first) it reaches ``fault(<point>)``: a crash at an
exact moment of a write, for the kill-and-resume tests (docs/reliability.md lists the points).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import tempfile
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

__all__ = ["write_bytes", "write_text", "replace_dir", "interrupted_replacement", "fault"]

_reached: Counter = Counter()


def fault(point: str) -> None:
    """Kill this process (SIGKILL, no clean-up) if ``RADP_FAULT`` names ``point``; a no-op otherwise."""
    spec = os.environ.get("RADP_FAULT")
    if not spec:
        return
    name, _, n = spec.rpartition(":")
    if not n.isdigit():
        name, n = spec, ""
    if name != point:
        return
    _reached[point] += 1
    if _reached[point] == (int(n) if n else 1):
        os.kill(os.getpid(), signal.SIGKILL)


def _default_mode(folder: bool = False) -> int:
    """What a new file (0o666) or folder (0o777) gets under the process's umask."""
    umask = os.umask(0)
    os.umask(umask)
    return (0o777 if folder else 0o666) & ~umask


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a folder be opened
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Replace ``path`` by ``data`` atomically (see the module docstring); returns the path."""
    path = Path(path)
    mode = path.stat().st_mode & 0o7777 if path.exists() else _default_mode()
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}-", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            fault(f"write:{path.name}")
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
    _sweep(path, f".{path.name}.*-*.tmp")
    return path


def write_text(path: str | Path, text: str) -> Path:
    """:func:`write_bytes` of UTF-8 text."""
    return write_bytes(path, text.encode("utf-8"))


def interrupted_replacement(path: str | Path) -> Path | None:
    """The old copy a crashed :func:`replace_dir` left beside a missing ``path``, or None."""
    path = Path(path)
    old = sorted(path.parent.glob(f"{path.name}.old-*")) if path.parent.is_dir() else []
    return old[-1] if old and not path.exists() else None


@contextlib.contextmanager
def replace_dir(path: str | Path) -> Iterator[Path]:
    """Yield an empty folder beside ``path``; on success it replaces ``path`` (see the module docstring).

    The new folder's files keep the permission bits of the old folder's files of the same name.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{str(path)!r} exists and is not a folder")
    new = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.new-{os.getpid()}-"))
    try:
        yield new
        for f in new.iterdir():
            old_f = path / f.name
            mode = old_f.stat().st_mode & 0o7777 if old_f.is_file() else _default_mode()
            if f.is_file():
                with open(f, "rb") as fh:
                    os.fsync(fh.fileno())
                os.chmod(f, mode)
        os.chmod(new, path.stat().st_mode & 0o7777 if path.is_dir() else _default_mode(folder=True))
        _fsync_dir(new)
    except BaseException:
        shutil.rmtree(new, ignore_errors=True)
        raise
    aside = path.parent / f"{path.name}.old-{os.getpid()}"
    if path.exists():
        os.rename(path, aside)
        fault(f"swap:{path.name}")
    os.rename(new, path)
    _fsync_dir(path.parent)
    shutil.rmtree(aside, ignore_errors=True)
    _sweep(path, f".{path.name}.new-*-*", f"{path.name}.old-*")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _sweep(path: Path, *patterns: str) -> None:
    """Remove what crashed writers of ``path`` left beside it (names carry the writer's pid; live ones stay)."""
    for pattern in patterns:
        for p in path.parent.glob(pattern):
            m = re.search(r"(?:new-|old-|\.)(\d+)(?:-|$)", p.name[len(path.name) + 1:])
            if m is None or int(m.group(1)) == os.getpid() or _pid_alive(int(m.group(1))):
                continue
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()

