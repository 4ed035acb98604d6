"""Crash-safe file output: every file or folder radp replaces is written beside its target and renamed.

- :func:`write_bytes` / :func:`write_text`: a temporary file in the target's folder, flushed and fsynced, then
  ``os.replace``-d over the target. A reader sees the old file or the new one, never a mix or a truncation. The
  new file gets the old file's permission bits, or ``0o666 & ~umask`` for a new file (what ``open(..., "w")``
  gives), never ``mkstemp``'s 0600.
- :func:`replace_dir`: a context manager yielding a fresh sibling folder to write into; on a clean exit the
  folder takes the target's place (the old one is renamed aside first, then removed), on an exception it is
  deleted and the target is untouched. A crash between the two renames leaves no target and the complete old
  folder at ``<target>.old-<pid>``: :func:`recover` renames it back (loaders call it before reading, and
  :func:`replace_dir` before writing), so nothing is lost and the next write does not sweep the old copy away.
- :func:`locked`: one writer per output. ``<target>.lock`` beside the target holds the writer's pid, host, start
  time and command line; a second writer gets :class:`OutputLocked` (a ``ValueError``) naming them. A lock whose
  process is gone (same host, pid not alive) is stale and taken over; one from another host is never guessed at.

Leftovers of writers that were killed (temporary files and folders, an old folder set aside) carry the writer's
pid in their name; the next successful write of the same target removes those whose process is gone.

Fault injection (tests only): with ``RADP_FAULT=<point>`` or ``RADP_FAULT=<point>:<n>`` in the environment the
process kills itself with SIGKILL the n-th time (default first) it reaches ``fault(<point>)``: a crash at an
exact moment of a write, for the kill-and-resume tests (docs/reliability.md lists the points); with
``RADP_FAULT_SIGNAL=INT`` it sends itself SIGINT there instead (a Ctrl-C at an exact moment).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

__all__ = ["write_bytes", "write_text", "replace_dir", "interrupted_replacement", "recover", "locked", "OutputLocked",
           "check_writable", "fault"]

_reached: Counter = Counter()


def fault(point: str) -> None:
    """Kill this process (SIGKILL, no clean-up) if ``RADP_FAULT`` names ``point``; a no-op otherwise.

    With ``RADP_FAULT_SIGNAL=INT`` the process sends itself SIGINT instead (what Ctrl-C sends: Python raises
    ``KeyboardInterrupt`` at that point, and the clean-up runs)."""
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
        os.kill(os.getpid(), signal.SIGINT if os.environ.get("RADP_FAULT_SIGNAL") == "INT" else signal.SIGKILL)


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


def recover(path: str | Path) -> Path | None:
    """Undo a crash between the two renames of :func:`replace_dir`: if ``path`` is missing and a dead writer left
    its complete old copy at ``<path>.old-<pid>``, rename it back. Returns the recovered path, else None (a live
    writer's copy is left alone: it is between its renames right now)."""
    path = Path(path)
    old = interrupted_replacement(path)
    if old is None:
        return None
    m = re.fullmatch(re.escape(path.name) + r"\.old-(\d+)", old.name)
    if m is None or (int(m.group(1)) != os.getpid() and _pid_alive(int(m.group(1)))):
        return None
    try:
        os.rename(old, path)
    except OSError:
        return None
    _fsync_dir(path.parent)
    print(f"radp: recovered {str(path)!r} from {old.name} (left by an interrupted write)", file=sys.stderr)
    return path


@contextlib.contextmanager
def replace_dir(path: str | Path) -> Iterator[Path]:
    """Yield an empty folder beside ``path``; on success it replaces ``path`` (see the module docstring).

    The new folder's files keep the permission bits of the old folder's files of the same name.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recover(path)  # an interrupted earlier swap: its old copy back first, so this write replaces it normally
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



def check_writable(path: str | Path, what: str = "output") -> Path:
    """``path`` if a file or folder can be created there; else ``ValueError`` naming ``what`` and the reason.

    Checked before any work, so a long run never ends by failing to write its result: every existing ancestor must
    be a folder, and the nearest one must take a new file (a probe file is created and removed: permissions,
    read-only mounts and full quotas all show). Nothing is left behind; missing folders are not created.
    """
    path = Path(path)
    anc = next(p for p in (path.parent, *path.parent.parents) if p.exists())  # the nearest existing ancestor
    if not anc.is_dir():
        raise ValueError(f"{what} {str(path)!r}: {str(anc)!r} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(dir=anc, prefix=".radp-write-probe-")
    except OSError as e:
        raise ValueError(f"{what} {str(path)!r}: cannot write in {str(anc)!r} ({e.strerror or e})") from None
    os.close(fd)
    os.unlink(probe)
    return path


class OutputLocked(ValueError):
    """Another process is writing the same output (see :func:`locked`)."""


def _lock_path(path: Path) -> Path:
    return path.parent / f"{path.name}.lock"


def _holder(lock: Path) -> dict | None:
    try:
        d = json.loads(lock.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


@contextlib.contextmanager
def locked(path: str | Path, what: str = "output") -> Iterator[Path]:
    """Hold ``<path>.lock`` while writing ``path`` (a file or a folder, which need not exist yet).

    The lock file is created complete (written beside and hard-linked into place, which fails if it exists), so a
    reader never sees half a lock. If it exists: a lock of this host whose pid is not alive (a killed writer) is
    removed and taken; any other raises :class:`OutputLocked` naming the holder, before anything is written. The
    lock is removed on exit if it is still this process's.

    Args:
        path: the output; what: its kind, for the message (``"--out"``, ``"dataset"``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = _lock_path(path)
    me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
          "command": " ".join(sys.argv)[:500]}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{lock.name}.{os.getpid()}-", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(me, f)
    try:
        for _ in range(3):
            try:
                os.link(tmp, lock)
                break
            except FileExistsError:
                h = _holder(lock)
                if h is None:
                    continue  # released meanwhile: try again
                pid, host = h.get("pid"), h.get("host")
                stale = host == me["host"] and isinstance(pid, int) and not _pid_alive(pid)
                if not stale:
                    who = (f"pid {pid} on {host}, since {h.get('started')}: {h.get('command')!r}" if h else
                           "an unreadable lock file")
                    raise OutputLocked(
                        f"{what} {str(path)!r} is being written by another radp process ({who}); wait for it to finish "
                        f"or choose another path. If that process is gone (another host's cannot be checked from "
                        f"here), delete {str(lock)!r}") from None
                with contextlib.suppress(FileNotFoundError):
                    aside = lock.with_name(f".{lock.name}.stale-{os.getpid()}")
                    os.rename(lock, aside)  # one taker: the rename moves the stale lock exactly once
                    aside.unlink()
        else:
            raise OutputLocked(f"{what} {str(path)!r}: could not take {str(lock)!r} (other writers keep taking it)")
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    try:
        yield lock
    finally:
        h = _holder(lock)
        if h and h.get("pid") == me["pid"] and h.get("host") == me["host"]:
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()
