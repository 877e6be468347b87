"""Small helpers shared across the package: atomic file writes, a file lock and the logger factory.

Every output of the package goes through :func:`write_file_atomically` (or :func:`write_folder_atomically`):
the data is written to a hidden temporary sibling, flushed to disk, then renamed into place, so a reader sees the
old output or the new one, never half of one. With ``overwrite=False`` the final step is create-exclusive (a hard
link, or a rename under :func:`file_lock`), so of two writers to one path exactly one wins and the other gets
:class:`~sb3_bisim.errors.OutputExistsError`. A temporary carries its writer's pid; the next writer of the same
path removes the temporaries of writers that are no longer running (killed mid-write).
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import pathlib
import re
import shutil
import sys
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import torch as th
from stable_baselines3.common.logger import HumanOutputFormat, KVWriter, Logger, make_output_format

from sb3_bisim.errors import OutputExistsError

try:  # POSIX; the package's MuJoCo envs need Linux or macOS anyway
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

# errors of os.link / renameat2 where the filesystem or libc cannot do it; we then fall back to a rename under a lock
_NOT_SUPPORTED = {errno.EPERM, errno.EXDEV, errno.EMLINK, errno.ENOTSUP, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}
_AT_FDCWD, _RENAME_NOREPLACE = -100, 1


def temp_name(path: str | os.PathLike, kind: str = "tmp") -> pathlib.Path:
    """A hidden, unique sibling of ``path`` (same folder, so that a rename is atomic) that names this process.

    :param path: the final path
    :param kind: a lowercase word saying what the temporary is for (``tmp``, ``old``)
    :return: ``<folder>/.<name>.<kind>-<pid>-<8 hex digits>``
    """
    path = pathlib.Path(path)
    return path.with_name(f".{path.name}.{kind}-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def _pid_running(pid: int) -> bool:
    if pid == os.getpid():
        return True  # another thread of ours may be writing it
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # alive, owned by someone else
    except OSError:
        return True  # cannot tell: keep the file
    return True


def remove_stale_temps(path: str | os.PathLike) -> list[pathlib.Path]:
    """Remove the temporaries of ``path`` (see :func:`temp_name`) left by writers that are no longer running.

    :param path: the final path whose temporaries to look for
    :return: the temporaries removed
    """
    path = pathlib.Path(path)
    pattern = re.compile(rf"\.{re.escape(path.name)}\.[a-z]+-(\d+)-[0-9a-f]{{8}}")
    try:
        names = os.listdir(path.parent)
    except OSError:
        return []
    removed = []
    for name in names:
        match = pattern.fullmatch(name)
        if match and not _pid_running(int(match.group(1))):
            stale = path.parent / name
            _remove(stale)
            removed.append(stale)
    return removed


def _remove(path: pathlib.Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _fsync(path: pathlib.Path) -> None:
    """Flush a file, or a folder's entries, to disk (best effort where the OS cannot open folders)."""
    flags = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) if path.is_dir() else os.O_RDONLY
    try:
        fd = os.open(path, flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_tree(path: pathlib.Path) -> None:
    if path.is_dir() and not path.is_symlink():
        for folder, _, files in os.walk(path):
            for name in files:
                _fsync(pathlib.Path(folder) / name)
            _fsync(pathlib.Path(folder))
    else:
        _fsync(path)


def _exists(path: pathlib.Path) -> bool:
    return path.exists() or path.is_symlink()


def _refuse_existing(path: pathlib.Path) -> None:
    if _exists(path):
        raise OutputExistsError(f"{path}: already exists; not overwritten (pass overwrite=True to replace it)")


def _publish(tmp: pathlib.Path, path: pathlib.Path, overwrite: bool) -> None:
    """Move the finished ``tmp`` to ``path``: a rename, or create-exclusive when ``overwrite`` is False."""
    if overwrite:
        if tmp.is_dir() and _exists(path):
            _swap_folder(tmp, path)
        else:
            os.replace(tmp, path)
        return
    if not tmp.is_dir():
        try:
            os.link(tmp, path)  # fails with EEXIST if anything is there: the atomic create-exclusive step
            return
        except FileExistsError:
            raise OutputExistsError(f"{path}: already exists; not overwritten (pass overwrite=True to replace it)") from None
        except OSError as error:
            if error.errno not in _NOT_SUPPORTED:
                raise
    elif _rename_noreplace(tmp, path):
        return
    # no create-exclusive primitive here: check and rename under the path's lock, which every writer of this
    # package takes (a plain rename onto an empty folder or onto a file would replace it)
    with file_lock(path):
        _refuse_existing(path)
        os.replace(tmp, path)


def _rename_noreplace(tmp: pathlib.Path, path: pathlib.Path) -> bool:
    """Linux's ``renameat2(RENAME_NOREPLACE)``: an atomic rename that fails if ``path`` exists; False if unavailable."""
    renameat2 = getattr(_libc(), "renameat2", None)
    if renameat2 is None:
        return False
    if renameat2(_AT_FDCWD, os.fsencode(tmp), _AT_FDCWD, os.fsencode(path), _RENAME_NOREPLACE) == 0:
        return True
    code = ctypes.get_errno()
    if code == errno.EEXIST or code == errno.ENOTEMPTY:
        raise OutputExistsError(f"{path}: already exists; not overwritten (pass overwrite=True to replace it)")
    if code in _NOT_SUPPORTED:
        return False
    raise OSError(code, os.strerror(code), str(tmp), None, str(path))


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def _swap_folder(tmp: pathlib.Path, path: pathlib.Path) -> None:
    # a folder cannot replace another in one rename: move the old one aside, and back if the swap fails
    old = temp_name(path, "old")
    os.replace(path, old)
    try:
        os.replace(tmp, path)
    except BaseException:
        os.replace(old, path)
        raise
    _remove(old)


def _write_atomically(path: pathlib.Path, write: Callable[[pathlib.Path], Any], overwrite: bool, folder: bool) -> pathlib.Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path)
    if not overwrite:
        _refuse_existing(path)  # fail before the (possibly long) write; the final step checks again
    tmp = temp_name(path)
    try:
        if folder:
            tmp.mkdir()
        write(tmp)
        _fsync_tree(tmp)  # the data is on disk before its name is
        _publish(tmp, path, overwrite)
    finally:
        if _exists(tmp):  # after a failure, or after a hard link (then the data lives on under ``path``)
            _remove(tmp)
    _fsync(path.parent)
    return path


def write_file_atomically(path: str | os.PathLike, write: Callable[[pathlib.Path], Any], *,
                          overwrite: bool = True) -> pathlib.Path:
    """Call ``write(tmp)`` on a hidden temporary sibling of ``path``, flush it to disk, then move it to ``path``.

    An exception (or an interrupt) leaves the old file or none, never half a file, and removes the temporary.
    Temporaries of ``path`` left by killed writers are removed first.

    :param path: the file to write
    :param write: fills the temporary file it is given (the folder exists)
    :param overwrite: replace an existing ``path`` (a rename); when False the file is created exclusively
        (a hard link), so that of two writers exactly one succeeds
    :return: ``path``
    :raises OutputExistsError: when ``overwrite`` is False and ``path`` exists, before ``write`` is called or
        after (another writer was faster)
    """
    return _write_atomically(pathlib.Path(path), write, overwrite, folder=False)


def write_folder_atomically(path: str | os.PathLike, write: Callable[[pathlib.Path], Any], *,
                            overwrite: bool = True) -> pathlib.Path:
    """Like :func:`write_file_atomically` for a folder: ``write(tmp)`` fills an empty temporary folder.

    With ``overwrite=False`` the final rename happens under :func:`file_lock` of ``path`` after checking that
    ``path`` does not exist; with ``overwrite=True`` an existing folder is moved aside, replaced, then removed.

    :param path: the folder to write
    :param write: fills the (existing, empty) temporary folder it is given
    :param overwrite: replace an existing ``path``
    :return: ``path``
    :raises OutputExistsError: when ``overwrite`` is False and ``path`` exists
    """
    return _write_atomically(pathlib.Path(path), write, overwrite, folder=True)


def write_json_atomically(path: str | os.PathLike, payload: dict[str, Any], *, overwrite: bool = True) -> pathlib.Path:
    """Write ``payload`` as indented JSON through :func:`write_file_atomically`.

    Values JSON cannot hold (paths, numpy scalars) are written as their ``str``.

    :param path: the ``.json`` file
    :param payload: the record
    :param overwrite: replace an existing file
    :return: ``path``
    """
    text = json.dumps(payload, indent=2, default=str) + "\n"  # serialise first: a bad payload writes nothing
    return write_file_atomically(path, lambda tmp: tmp.write_text(text), overwrite=overwrite)


def atomic_torch_save(payload: Any, path: str | os.PathLike, *, overwrite: bool = True) -> pathlib.Path:
    """``torch.save`` through :func:`write_file_atomically`.

    :param payload: what to save
    :param path: the file
    :param overwrite: replace an existing file
    :return: ``path``
    """
    return write_file_atomically(path, lambda tmp: _torch_save(payload, tmp), overwrite=overwrite)


def _torch_save(payload: Any, tmp: pathlib.Path) -> None:
    """``th.save`` through a Python file object, so that a failed write (a full disk) is the file's ``OSError``, not
    the ``RuntimeError`` torch's zip writer raises on top of it."""
    try:
        with open(tmp, "wb") as file:
            th.save(payload, file)
    except RuntimeError as error:
        if isinstance(error.__context__, OSError):
            raise error.__context__ from None
        raise


def lock_name(path: str | os.PathLike) -> pathlib.Path:
    """The lock file :func:`file_lock` uses for ``path``: ``<folder>/.<name>.lock``."""
    path = pathlib.Path(path)
    return path.with_name(f".{path.name}.lock")


@contextmanager
def file_lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` (on its sibling ``.<name>.lock``) while the block runs; blocks to get it.

    The lock is an ``fcntl.flock`` on an open file: the OS releases it when the holder exits or is killed, so a
    crashed holder never leaves the path locked. The lock file itself stays (removing it would race). Not
    reentrant: the same process taking the same path's lock twice waits for itself.

    :param path: the path to guard (it need not exist; its folder is created)
    """
    lock = lock_name(path)
    lock.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX)
        else:  # pragma: no cover - Windows: msvcrt's lock retries for about 10 s, then raises
            import msvcrt

            msvcrt.locking(fd, msvcrt.LK_LOCK, 1)
        yield
    finally:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def available_memory() -> int | None:
    """Bytes of memory this process can still allocate, roughly: ``MemAvailable`` of ``/proc/meminfo`` (or the OS's
    free pages), capped by a cgroup v2 limit when one is set; None when the OS says nothing.

    Readers compare a file's declared array sizes with it before reading, so that a file declaring 1e12 rows fails
    at once with a named error instead of a ``MemoryError`` after trying to allocate it.
    """
    candidates = [_meminfo_available(), _cgroup_available()]
    known = [value for value in candidates if value is not None]
    if not known:
        try:
            known = [os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")]
        except (ValueError, OSError, AttributeError):
            return None
    return min(known)


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo") as file:
            for line in file:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_available() -> int | None:
    try:
        limit = pathlib.Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit == "max":
            return None
        return int(limit) - int(pathlib.Path("/sys/fs/cgroup/memory.current").read_text().strip())
    except (OSError, ValueError):
        return None


def format_bytes(size: float) -> str:
    """``1.5 GiB`` style."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(size) < 1024 or unit == "PiB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{size:.1f} PiB"  # pragma: no cover


def make_logger(folder: str | os.PathLike | None, verbose: int = 0, formats: Sequence[str] | None = None) -> Logger:
    """SB3's logger: stdout when ``verbose >= 1``, csv and tensorboard (when installed) in ``folder`` when given.

    With neither, the logger is silent and writes nothing.

    :param folder: the run folder for the csv and tensorboard files (None: no files)
    :param verbose: 1 or more also prints to stdout
    :param formats: SB3's format names (``stdout``, ``csv``, ``tensorboard``, ``json``, ``log``) instead of the
        defaults; file formats need ``folder``
    :return: the logger
    """
    if formats is None:
        formats = ["stdout"] if verbose >= 1 else []
        if folder is not None:
            formats = [*formats, "csv", *(["tensorboard"] if _tensorboard_installed() else [])]
    outputs: list[KVWriter] = []
    for name in formats:
        if name == "stdout":
            outputs.append(HumanOutputFormat(sys.stdout))
        elif folder is None:
            raise ValueError(f"formats: {name!r} writes files, expected a folder, got None")
        else:
            outputs.append(make_output_format(name, str(folder)))
    return Logger(folder=None if folder is None else str(folder), output_formats=outputs)


def _tensorboard_installed() -> bool:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True
