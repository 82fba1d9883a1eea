"""Writing records so that a kill, a full disk or a second process never leaves a mix.

* `write_bytes_atomically`: one file; a reader sees the old file or the whole new one, and the temporary
  file is removed when the write fails (a full disk leaves nothing behind).
* `write_unit`: several files of one record (``metrics.json`` beside ``per_example.csv``) written into a
  new directory that then takes the place of the old one in one step (``renameat2(RENAME_EXCHANGE)``
  on Linux), so a reader sees the old record or the new one, never the new JSON beside the old CSV.
* `WorkdirLock`: one training per work dir. An advisory ``flock`` on ``workdir/.lock``; the kernel drops
  it when its process dies, so a killed run never leaves a lock that blocks the next one, and the pid
  it wrote says whose lock was taken over.
* `read_jsonl`: a JSON-lines log whose last line a kill cut short.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import shutil
import socket
import sys
from pathlib import Path
from typing import Mapping

__all__ = ["write_bytes_atomically", "write_unit", "WorkdirLock", "LockedError", "read_jsonl", "pid_alive",
           "DISK_FULL_ERRNOS"]

# The errors of a write that more space (or another disk) would fix.
DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


def _tmp_name(path: Path, kind: str = "tmp") -> Path:
    return path.with_name(f".{path.name}.{kind}{os.getpid()}")


def _remove(path: Path) -> None:
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
    except OSError:
        pass


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_bytes_atomically(path, data: bytes) -> Path:
    """Write ``data`` to ``path``: a reader sees the old file or the whole new one; on failure (a full
    disk, a signal) the temporary file is removed and the old file is left as it was."""
    path = Path(path)
    tmp = _tmp_name(path)
    try:
        _write_synced(tmp, data)
        os.replace(tmp, path)
    except OSError as e:
        _remove(tmp)
        raise OSError(e.errno, e.strerror, str(path)) from None  # the file asked for, not the temporary one
    except BaseException:
        _remove(tmp)
        raise
    return path


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _clean_stale(out: Path) -> None:
    """Remove temporary siblings ``.<name>.tmp<pid>`` / ``.old<pid>`` of ``out`` whose writer is gone."""
    for p in out.parent.glob(f".{out.name}.*"):
        for kind in ("tmp", "old"):
            tail = p.name[len(f".{out.name}."):]
            if tail.startswith(kind) and tail[len(kind):].isdigit() and not pid_alive(int(tail[len(kind):])):
                _remove(p)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):  # a file system without the exchange
        return False
    raise OSError(err, os.strerror(err), str(b))


def _link_or_copy(src, dst) -> None:
    try:
        os.link(src, dst, follow_symlinks=False)
    except OSError:
        shutil.copy2(src, dst, follow_symlinks=False)


def write_unit(out, files: Mapping[str, bytes]) -> Path:
    """Write ``files`` ({name: bytes}) as directory ``out``, all of them or none.

    The files are written into a new sibling directory, which then takes the place of ``out`` in one
    step; other entries already in ``out`` (not named in ``files``) are carried over (hard links where
    the file system allows). A failure removes the new directory and leaves ``out`` as it was. Where
    the atomic exchange is missing, the old directory is renamed aside and the new one renamed into
    place (a reader may then briefly find no ``out``, never a mix).
    """
    out = Path(os.path.abspath(out))  # "." and ".." name their directory
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out} is a file, not a directory")
    out.parent.mkdir(parents=True, exist_ok=True)
    _clean_stale(out)
    tmp = _tmp_name(out)
    _remove(tmp)
    try:
        tmp.mkdir()
        if out.is_dir():
            for entry in out.iterdir():
                if entry.name in files:
                    continue
                dst = tmp / entry.name
                if entry.is_dir() and not entry.is_symlink():
                    shutil.copytree(entry, dst, symlinks=True, copy_function=_link_or_copy)
                else:
                    _link_or_copy(entry, dst)
        for name, data in files.items():
            _write_synced(tmp / name, data)
        if not out.exists():
            os.rename(tmp, out)
        elif _exchange(tmp, out):
            _remove(tmp)  # now the old record
        else:
            old = _tmp_name(out, "old")
            os.rename(out, old)
            os.rename(tmp, out)
            _remove(old)
    except OSError as e:
        _remove(tmp)
        name = Path(e.filename).name if e.filename else None
        raise OSError(e.errno, e.strerror, str(out / name) if name in files else str(out)) from None
    except BaseException:
        _remove(tmp)
        raise
    return out


class LockedError(RuntimeError):
    """Another live process holds the lock; ``owner`` is what it wrote (pid, host)."""

    def __init__(self, message: str, owner: dict):
        super().__init__(message)
        self.owner = owner


class WorkdirLock:
    """An exclusive lock on ``workdir/.lock`` for one process (``with WorkdirLock(w): ...``).

    `acquire` raises `LockedError` when another live process holds it. A lock file left by a process
    that died (SIGKILL, a crash, a lost machine) holds no ``flock`` any more: it is taken over, and
    ``taken_over`` is the dead owner's record so the caller can say so. The lock is advisory and local
    to the machine: processes that share the work dir over NFS from several hosts are not excluded.
    """

    NAME = ".lock"

    def __init__(self, workdir):
        self.path = Path(workdir) / self.NAME
        self.fd: int | None = None
        self.taken_over: dict | None = None

    def _read(self, fd: int) -> dict:
        try:
            os.lseek(fd, 0, os.SEEK_SET)
            raw = os.read(fd, 4096).decode("utf-8", "replace")
            d = json.loads(raw) if raw.strip() else {}
            return d if isinstance(d, dict) else {"raw": raw}
        except (OSError, ValueError):
            return {}

    def _refuse(self, fd: int):
        owner = self._read(fd)
        os.close(fd)
        who = f"process {owner.get('pid', '?')}" + (f" on {owner['host']}" if owner.get("host") else "")
        raise LockedError(f"{self.path.parent} is in use by another training ({who}, {self.path}); "
                          "wait for it to finish or use another --workdir", owner)

    def check(self) -> None:
        """`LockedError` when a live process holds the lock; creates and takes nothing."""
        import fcntl

        try:
            fd = os.open(self.path, os.O_RDWR)
        except (FileNotFoundError, NotADirectoryError):
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._refuse(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)

    def acquire(self) -> "WorkdirLock":
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(20):  # retried when the file was replaced between open and flock
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                self._refuse(fd)
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # the previous holder removed the file as we opened it: lock the new one
                os.close(fd)
                continue
            previous = self._read(fd)
            if previous.get("pid") not in (None, os.getpid()):
                self.taken_over = previous
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname()}).encode())
            os.fsync(fd)
            self.fd = fd
            return self
        raise OSError(f"{self.path}: could not lock (the file kept changing)")

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)  # removed while still locked: no one takes over a live lock
        finally:
            os.close(self.fd)
            self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def read_jsonl(path) -> tuple[list[dict], str | None]:
    """The records of a JSON-lines file and a note when its last line was cut short (dropped: what a
    kill during a write leaves). A bad line before the last one is corrupt data: `ValueError` naming
    the file and the line."""
    path = Path(path)
    text = path.read_text(errors="replace")
    lines = text.split("\n")
    records, note = [], None
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise ValueError("not a JSON object")
        except ValueError as e:
            last = all(not rest.strip() for rest in lines[n:])
            if last:
                note = f"{path}: dropped its last line {n}, cut short ({len(line)} characters; a killed run leaves it)"
                break
            raise ValueError(f"{path}: line {n} is not a JSON record ({e})") from None
        records.append(rec)
    return records, note
