"""Session folders on disk, written so that a power cut or kill -9 never leaves a broken map.

A session folder holds ``map.pgm`` + ``map.yaml`` (:mod:`drivers.formats.nav2map`), ``map.png``
(:mod:`drivers.formats.preview`), ``trajectory.tum`` (:mod:`drivers.formats.tum`) and ``session.json``;
``runtime.mapsave`` puts them together. This module is the storage under them.

Atomicity. One file: a temp file in the same folder, write, fsync, rename over the old name, fsync the
folder (rename is atomic within a file system; the folder fsync makes the rename itself durable). A
session is several files that must agree (map.yaml's origin belongs to one map.pgm), and no order of
single renames keeps a pair consistent, so a save is a small two-phase commit:

1. every file is staged as ``.<name>.new`` and fsynced; a failure here (disk full, permission,
   read-only) deletes the staged files and leaves the previous session untouched;
2. a journal ``.commit`` listing the staged files is written atomically: the commit point;
3. the staged files are renamed over the old ones, the folder is fsynced, the journal is removed.

:func:`recover` finishes a commit that was interrupted after step 2 (it only renames complete,
fsynced files) and deletes staged leftovers of one interrupted before it. The mapping task runs it on
every session folder at start-up and before each save, so after a crash the folder holds either the
previous save or the new one, never a mixture.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import time
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np

#: Names in a session folder.
MAP_PGM = "map.pgm"
MAP_YAML = "map.yaml"
MAP_PNG = "map.png"
TRAJECTORY = "trajectory.tum"
SESSION_JSON = "session.json"
JOURNAL = ".commit"
STAGED_SUFFIX = ".new"

# Indirections for the system calls, so tests can inject failures (disk full, EIO) precisely.
_open = os.open
_write = os.write
_fsync = os.fsync
_replace = os.replace
_close = os.close


class MapSaveError(Exception):
    """A save that failed; ``reason`` is a short cause a person understands ("no space left on
    device", "permission denied", "read-only file system", ...), ``path`` the file concerned."""

    def __init__(self, reason: str, path: str = "", errno_: Optional[int] = None) -> None:
        self.reason = reason
        self.path = path
        self.errno = errno_
        super().__init__(f"{reason}: {path}" if path else reason)


_REASONS = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EROFS: "read-only file system",
    errno.ENOENT: "folder does not exist",
    errno.ENOTDIR: "not a folder",
    errno.EIO: "input/output error (failing storage?)",
    errno.EFBIG: "file too large for this file system",
    errno.ENAMETOOLONG: "path too long",
}


def describe_oserror(e: OSError) -> str:
    """The short reason for an OSError, for status and the log."""
    if e.errno in _REASONS:
        return _REASONS[e.errno]
    return e.strerror or str(e) or type(e).__name__


def save_error(e: OSError, path: Union[str, os.PathLike]) -> MapSaveError:
    """The :class:`MapSaveError` for an OSError on ``path`` (raise it ``from e``)."""
    return MapSaveError(describe_oserror(e), str(path), e.errno)


def fsync_dir(folder: Union[str, os.PathLike]) -> None:
    """fsync a folder so that renames and creations inside it survive a power cut."""
    fd = _open(str(folder), os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        _fsync(fd)
    finally:
        _close(fd)


Content = Union[bytes, bytearray, memoryview, np.ndarray, Sequence[Any]]


def content_parts(data: Content) -> List[memoryview]:
    """A file's content as byte views: one buffer, or a sequence of buffers written in order (so a
    header and a big array need not be concatenated into one more copy)."""
    if isinstance(data, (bytes, bytearray, memoryview, np.ndarray)):
        data = [data]
    out = []
    for part in data:
        if isinstance(part, np.ndarray):
            part = np.ascontiguousarray(part)
        out.append(memoryview(part).cast("B"))
    return out


def content_bytes(data: Content) -> bytes:
    """The bytes of a file content (see :func:`content_parts`)."""
    return b"".join(bytes(p) for p in content_parts(data))


def _write_fsynced(path: Path, data: Content) -> None:
    """Create ``path`` (must not exist), write everything, fsync, close; remove it on failure."""
    fd = _open(str(path), os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
    ok = False
    try:
        for view in content_parts(data):
            while view:
                n = _write(fd, view[: 1 << 22])
                if n <= 0:  # pragma: no cover - os.write raises instead
                    raise OSError(errno.EIO, "short write")
                view = view[n:]
        _fsync(fd)
        ok = True
    finally:
        try:
            _close(fd)
        except OSError:
            ok = False
        if not ok:
            try:
                os.unlink(path)
            except OSError:
                pass


def atomic_write(path: Union[str, os.PathLike], data: Content) -> None:
    """Replace ``path`` with ``data`` atomically and durably; raises :class:`MapSaveError`.

    On any failure the previous file is unchanged and no temp file is left behind.
    """
    p = Path(path)
    tmp = p.with_name(f".{p.name}.tmp.{os.getpid()}.{time.monotonic_ns()}")
    try:
        _write_fsynced(tmp, data)
        try:
            _replace(str(tmp), str(p))
        except OSError:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise
        fsync_dir(p.parent)
    except OSError as e:
        raise save_error(e, p) from e


def commit_files(folder: Union[str, os.PathLike], files: Mapping[str, Content]) -> None:
    """Write several files in ``folder`` so that all or none of them change (see module doc)."""
    d = Path(folder)
    recover(d)
    staged: List[Path] = []
    try:
        for name, data in files.items():
            _check_name(name)
            sp = d / f".{name}{STAGED_SUFFIX}"
            try:
                os.unlink(sp)
            except FileNotFoundError:
                pass
            except OSError as e:
                raise save_error(e, sp) from e
            try:
                _write_fsynced(sp, data)
            except OSError as e:
                raise save_error(e, d / name) from e
            staged.append(sp)
        journal = json.dumps({"files": list(files), "written": time.time()}).encode()
        atomic_write(d / JOURNAL, journal)
    except BaseException:
        for sp in staged:
            try:
                os.unlink(sp)
            except OSError:
                pass
        raise
    # Past the commit point: from here on, recover() would finish the job after a crash.
    try:
        _finish(d, list(files))
    except OSError as e:
        raise save_error(e, d) from e


def _check_name(name: str) -> None:
    if not name or "/" in name or name.startswith(".") or name in (JOURNAL,):
        raise ValueError(f"bad session file name {name!r}")


def _finish(d: Path, names: Sequence[str]) -> None:
    for name in names:
        sp = d / f".{name}{STAGED_SUFFIX}"
        if sp.exists():
            _replace(str(sp), str(d / name))
    fsync_dir(d)
    try:
        os.unlink(d / JOURNAL)
    except FileNotFoundError:
        pass
    fsync_dir(d)


def recover(folder: Union[str, os.PathLike]) -> List[str]:
    """Finish or roll back an interrupted :func:`commit_files` in ``folder``; returns what it did.

    With a journal: rename the staged files it lists (they were complete and fsynced before the
    journal was written), then drop it. Without one: delete staged files and temp files (a save that
    died before its commit point; the previous files are the valid ones).
    """
    d = Path(folder)
    done: List[str] = []
    if not d.is_dir():
        return done
    jp = d / JOURNAL
    if jp.exists():
        try:
            names = json.loads(jp.read_bytes())["files"]
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise ValueError("bad journal")
            for n in names:
                _check_name(n)
        except (ValueError, KeyError, TypeError, OSError):
            names = None
        if names is not None:
            _finish(d, names)
            done.append(f"completed an interrupted save of {', '.join(names)}")
        else:  # a journal is written atomically, so this means someone edited it: keep old files
            os.unlink(jp)
            done.append("removed an unreadable journal")
    for p in d.iterdir():
        n = p.name
        if n.startswith(".") and (n.endswith(STAGED_SUFFIX) or ".tmp." in n):
            try:
                p.unlink()
                done.append(f"removed {n}")
            except OSError:
                pass
    return done


# ---------------------------------------------------------------------------------------------
# Session folders
# ---------------------------------------------------------------------------------------------

SESSION_NAME_FORMAT = "%Y-%m-%dT%H-%M-%S"
LATEST = "latest"


def check_writable(folder: Union[str, os.PathLike]) -> Optional[str]:
    """None when ``folder`` exists (or can be created) and accepts a new, fsynced file; otherwise the
    reason ("permission denied", "read-only file system", "no space left on device", ...)."""
    d = Path(folder)
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".scout-write-test.{os.getpid()}.{time.monotonic_ns()}"
        _write_fsynced(probe, b"scout")
        os.unlink(probe)
    except OSError as e:
        return f"{describe_oserror(e)} ({d})"
    return None


def new_session_folder(maps_dir: Union[str, os.PathLike], when: Optional[_dt.datetime] = None) -> Path:
    """Create ``maps_dir/<start time>`` (``2026-12-12T10-03-22``, local time; ``-2``, ``-3``... when a
    folder of that second exists) and point ``maps_dir/latest`` at it."""
    base = Path(maps_dir)
    try:
        base.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise save_error(e, base) from e
    name = (when or _dt.datetime.now()).strftime(SESSION_NAME_FORMAT)
    for k in range(1, 1000):
        cand = base / (name if k == 1 else f"{name}-{k}")
        try:
            cand.mkdir()
            break
        except FileExistsError:
            continue
        except OSError as e:
            raise save_error(e, cand) from e
    else:  # pragma: no cover - a thousand sessions in one second
        raise MapSaveError("too many sessions in one second", str(base))
    try:
        fsync_dir(base)
    except OSError as e:
        raise save_error(e, base) from e
    point_latest(base, cand)
    return cand


def point_latest(maps_dir: Union[str, os.PathLike], folder: Optional[Union[str, os.PathLike]]) -> None:
    """Atomically (re)point the ``latest`` symlink at ``folder`` (relative), or remove it (None)."""
    base = Path(maps_dir)
    link = base / LATEST
    try:
        if folder is None:
            if link.is_symlink():
                link.unlink()
                fsync_dir(base)
            return
        tmp = base / f".{LATEST}.tmp.{os.getpid()}.{time.monotonic_ns()}"
        os.symlink(Path(folder).name, tmp)
        try:
            _replace(str(tmp), str(link))
        except OSError:
            os.unlink(tmp)
            raise
        fsync_dir(base)
    except OSError as e:
        raise save_error(e, link) from e


def session_folders(maps_dir: Union[str, os.PathLike]) -> List[Path]:
    """Session folders under ``maps_dir``, oldest first (by name, which is the start time)."""
    base = Path(maps_dir)
    if not base.is_dir():
        return []
    return sorted(p for p in base.iterdir() if p.is_dir() and not p.is_symlink() and not p.name.startswith("."))


def recover_all(maps_dir: Union[str, os.PathLike]) -> Dict[str, List[str]]:
    """:func:`recover` every session folder (start-up after a crash); returns what was done."""
    out: Dict[str, List[str]] = {}
    for p in session_folders(maps_dir):
        try:
            done = recover(p)
        except OSError as e:
            done = [f"recovery failed: {describe_oserror(e)}"]
        if done:
            out[p.name] = done
    return out


__all__ = [
    "Content",
    "MapSaveError",
    "atomic_write",
    "check_writable",
    "commit_files",
    "content_bytes",
    "content_parts",
    "describe_oserror",
    "fsync_dir",
    "new_session_folder",
    "point_latest",
    "recover",
    "recover_all",
    "save_error",
    "session_folders",
]
