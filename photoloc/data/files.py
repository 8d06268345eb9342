"""Safe writes of data files: free-space checks, atomic replacement, clear errors on a full disk.

Every writer of data files (the frame cache, synth, export, eval reports) goes through these helpers so
that a full or unwritable disk gives a DataError naming the path and the space needed and free, never a
half-written file, a `Bus error` or a traceback, and the previous file (if any) stays as it was.

- `free_bytes(path)`: free bytes (for this user) on the file system that holds `path` (or its nearest
  existing parent).
- `require_free(path, needed, what)`: DataError before writing when fewer than `needed` bytes are free.
- `write_files_atomic({path: bytes})`: writes every file to a temporary file next to it, fsyncs, then renames
  them all into place; on any failure nothing is replaced and the temporaries are removed.
- `open_memmap_allocated(path, dtype, shape)`: a new writable .npy memory map whose blocks are allocated on
  disk first, so a full disk raises ENOSPC (an OSError) instead of killing the process with SIGBUS.
- `owner_alive(host, pid)`: whether the process that owns a temporary folder (named with its host and pid)
  still runs, so leftovers of killed processes can be removed.
- `write_folder_atomic(target, write, what)`: a whole folder (a synthetic scene, a traversal, a map) written into
  `.NAME.partial-HOST-PID` next to it and renamed into place, so a folder on disk is always whole;
  `recover_replaced(target)` finishes a replacement a killed writer left between its two renames.
- `file_sha256(path)`: hex SHA-256 of a file (SHA-NI makes it ~1.4 GB/s here: benchmarks/results/map_integrity.md);
  `verified_sha256(path, expected)`: whether a file matches, each (file, size, mtime, digest) hashed once per process.
- `read_json(path, what)`: a JSON file of bounded size and nesting -> DataError naming it (never a RecursionError).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import socket
import uuid
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from photoloc.errors import DataError

__all__ = ["free_bytes", "format_bytes", "require_free", "space_error", "write_files_atomic", "owner_alive",
           "is_disk_full", "open_memmap_allocated", "partial_folder", "recover_replaced", "remove_dead_partials",
           "write_folder_atomic", "file_sha256", "verified_sha256", "read_json", "JSON_MAX_BYTES", "JSON_MAX_DEPTH",
           "check_output_file"]



def margin_bytes(needed: int) -> int:
    """Bytes kept free beyond the exact size of a write (file-system metadata, rounding to blocks)."""
    return 64 * 1024 + needed // 100


def format_bytes(n: float) -> str:
    """A byte count for messages: '1.5 MB' (decimal units, as df -H)."""
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"  # pragma: no cover


def free_bytes(path: str | os.PathLike) -> int | None:
    """Free bytes available to this user on the file system of `path` or its nearest existing parent
    (None if none can be inspected)."""
    p = Path(path).absolute()
    for candidate in (p, *p.parents):
        try:
            return shutil.disk_usage(candidate).free
        except OSError:
            continue
    return None


def is_disk_full(exc: BaseException) -> bool:
    """Whether an OSError means the disk (or quota) is full: ENOSPC / EDQUOT, or numpy's short write
    (`ndarray.tofile`, used by np.save, raises "N requested and M written" without an errno)."""
    if not isinstance(exc, OSError):
        return False
    return exc.errno in (errno.ENOSPC, errno.EDQUOT) or (exc.errno is None and "requested and" in str(exc)
                                                        and "written" in str(exc))


def space_error(path: str | os.PathLike, needed: int | None, what: str) -> DataError:
    """The DataError for a full disk at `path`: names what was written, the bytes needed and free."""
    free = free_bytes(path)
    need = f"needs {format_bytes(needed)}" if needed is not None else "needs more space"
    have = f", {format_bytes(free)} free" if free is not None else ""
    return DataError(f"no space left on the device for {what} ({need}{have}); free some space or write "
                     "elsewhere", path)


def require_free(path: str | os.PathLike, needed: int, what: str) -> None:
    """Raise space_error before writing `needed` bytes under `path` when fewer (+ margin_bytes) are free."""
    free = free_bytes(path)
    if free is not None and free < needed + margin_bytes(needed):
        raise space_error(path, needed + margin_bytes(needed), what)


def _temp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def write_files_atomic(files: Mapping[str | os.PathLike, bytes], what: str = "output files") -> list[Path]:
    """Write several files so that each is either its old version or its complete new one.

    All contents are written to temporary files next to their targets and fsynced (the free space is
    checked first with the exact total size), then renamed into place. On a failure while writing, the
    temporaries are removed and no target is touched (renames need no space). Errors: the folder does not
    exist or is not a folder, not writable, full disk -> DataError naming the path (and for a full disk the
    bytes needed and free).
    """
    items = [(Path(p), data) for p, data in files.items()]
    for path, _ in items:
        parent = path.parent
        if not parent.is_dir():
            problem = "it is a file, not a folder" if parent.exists() else "the folder does not exist (create it first)"
            raise DataError(f"cannot write {path.name} into it: {problem}", parent)
        if path.is_dir():
            raise DataError("is a folder; give the file to write", path)
    by_folder: dict[Path, int] = {}
    for path, data in items:
        by_folder[path.parent] = by_folder.get(path.parent, 0) + len(data)
    for parent, size in by_folder.items():
        require_free(parent, size, what)
    temps: list[tuple[Path, Path]] = []
    current = items[0][0] if items else None
    try:
        for path, data in items:
            current = path
            tmp = _temp_name(path)
            temps.append((tmp, path))
            with open(tmp, "xb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
        for tmp, path in temps:
            current = path
            os.replace(tmp, path)
    except OSError as exc:
        if is_disk_full(exc):
            raise space_error(current, sum(len(d) for _, d in items), what) from None
        raise DataError(f"cannot write ({exc.strerror or exc})", current) from None
    finally:
        for tmp, _ in temps:
            try:
                tmp.unlink()
            except OSError:
                pass
    return [p for p, _ in items]


def open_memmap_allocated(path: str | os.PathLike, dtype: object, shape: tuple[int, ...]) -> np.memmap:
    """np.lib.format.open_memmap(path, "w+", dtype, shape) with the whole file allocated first
    (posix_fallocate): writing a sparse memory-mapped file on a full disk dies with SIGBUS, an allocation
    fails with ENOSPC (OSError naming `path`). File systems without fallocate support are used as they are."""
    header_only = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape)
    del header_only  # unmapped: the file holds the .npy header and a hole
    fd = os.open(path, os.O_RDWR)
    try:
        os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
    except OSError as exc:
        if exc.errno not in (errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
            raise OSError(exc.errno, exc.strerror, str(path)) from None
    finally:
        os.close(fd)
    return np.lib.format.open_memmap(path, mode="r+")


def owner_alive(host: str, pid: int) -> bool:
    """Whether process `pid` on `host` may still run: always True for another host (it cannot be checked)."""
    if host != socket.gethostname():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def partial_folder(root: str | os.PathLike, name: str) -> Path:
    """ROOT/.NAME.partial-HOST-PID: where a folder NAME is written before its rename into place."""
    return Path(root) / f".{name}.partial-{socket.gethostname()}-{os.getpid()}"


def remove_dead_partials(root: str | os.PathLike, name: str) -> None:
    """Delete ROOT/.NAME.partial-HOST-PID (and the older .NAME.partial-PID) folders whose process is gone."""
    prefix = f".{name}.partial-"
    for entry in Path(root).iterdir():
        if not entry.name.startswith(prefix):
            continue
        owner = entry.name[len(prefix):]
        host, _, pid = owner.rpartition("-")
        if pid.isdigit() and not owner_alive(host or socket.gethostname(), int(pid)):
            shutil.rmtree(entry, ignore_errors=True)


def recover_replaced(target: str | os.PathLike) -> None:
    """Finish a replacement that a killed writer left half-done: write_folder_atomic moves the old `target` to
    .NAME.old-HOST-PID, renames the new one into place, then deletes the old. Killed between the renames, the
    target is missing and the old one hidden: it is renamed back. Killed after them, the old one is removed.
    Only folders of processes that are gone are touched."""
    target = Path(target)
    prefix = f".{target.name}.old-"
    try:
        entries = sorted(target.parent.iterdir())
    except OSError:
        return
    for entry in entries:
        if not entry.name.startswith(prefix):
            continue
        host, _, pid = entry.name[len(prefix):].rpartition("-")
        if not pid.isdigit() or owner_alive(host or socket.gethostname(), int(pid)):
            continue
        if not target.exists() and not target.is_symlink():
            os.replace(entry, target)
        elif entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)


def write_folder_atomic(target: str | os.PathLike, write: Callable[[Path], None], what: str,
                        needed: Callable[[Path], int | None] | None = None) -> Path:
    """Write the folder `target` whole or not at all; returns `target`.

    `write(tmp)` fills tmp = partial_folder(parent, name) (an empty folder; leftovers of dead writers of the
    same name are removed first, and a replacement they left half-done is finished: recover_replaced). Then
    tmp replaces `target`: an old `target` is moved aside and deleted only once the new one is in place.
    Callers check before calling whether an existing `target` may be replaced. A full disk -> space_error
    naming the parent and `what` (with `needed(tmp)` bytes when given, called before tmp is removed); another
    OSError -> DataError naming the file; on any failure tmp is removed and `target` is as it was.
    """
    target = Path(target)
    parent = target.parent
    tmp = partial_folder(parent, target.name)
    try:
        try:
            parent.mkdir(parents=True, exist_ok=True)
            remove_dead_partials(parent, target.name)  # a killed writer's folder (SIGKILL) holds space
            recover_replaced(target)  # and one killed between its two renames hid the old target
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
            write(tmp)
            if target.exists() or target.is_symlink():
                old = parent / f".{target.name}.old-{socket.gethostname()}-{os.getpid()}"
                os.replace(target, old)
                try:
                    os.replace(tmp, target)
                except OSError:
                    os.replace(old, target)  # put the old one back
                    raise
                if old.is_dir() and not old.is_symlink():
                    shutil.rmtree(old, ignore_errors=True)
                else:
                    old.unlink()
            else:
                os.replace(tmp, target)
        except OSError as exc:
            full = is_disk_full(exc)
            size = needed(tmp) if full and needed is not None else None
            if full:
                raise space_error(parent, size, what) from None
            raise DataError(f"cannot write {what} ({exc.strerror or exc})", exc.filename or target) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes (map arrays, cache arrays, checkpoints)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


_VERIFIED: set[tuple] = set()  # (path, device, inode, size, mtime_ns, digest) already hashed by this process


def verified_sha256(path: str | os.PathLike, expected: object) -> bool:
    """Whether the file at `path` has the hex SHA-256 `expected` (False for a missing or non-string digest).
    A file already found to match in this process, unchanged since (same inode, size and mtime), is not hashed
    again: a map opened by the CLI and then by its localizer costs one pass."""
    if not isinstance(expected, str):
        return False
    st = os.stat(path)
    key = (str(Path(path).absolute()), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, expected)
    if key in _VERIFIED:
        return True
    if file_sha256(path) != expected:
        return False
    _VERIFIED.add(key)
    return True


JSON_MAX_BYTES = 16 * 1024 * 1024  #: the largest JSON file read_json reads (a map manifest is ~10 kB)
JSON_MAX_DEPTH = 32  #: the deepest nesting read_json accepts (a map manifest nests 4 deep)


def _depth(value: object) -> int:
    """Nesting depth of a parsed JSON value (iterative: no recursion limit)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, level = stack.pop()
        if isinstance(item, (dict, list)):
            deepest = max(deepest, level)
            children = item.values() if isinstance(item, dict) else item
            stack.extend((child, level + 1) for child in children if isinstance(child, (dict, list)))
    return deepest


def read_json(path: str | os.PathLike, what: str, max_bytes: int = JSON_MAX_BYTES,
              max_depth: int = JSON_MAX_DEPTH) -> object:
    """The parsed JSON file `path` -> DataError naming it when unreadable, not UTF-8, not JSON, larger than
    max_bytes or nested deeper than max_depth (`what` names the file's role in the message)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > max_bytes:
            raise DataError(f"{what} is {format_bytes(size)}, more than the {format_bytes(max_bytes)} accepted", path)
        with open(path, "rb") as fh:
            data = fh.read(max_bytes + 1)
        if len(data) > max_bytes:  # grew since the stat
            raise DataError(f"{what} is larger than the {format_bytes(max_bytes)} accepted", path)
        value = json.loads(data.decode("utf-8"))
    except DataError:
        raise
    except RecursionError:
        raise DataError(f"{what} is nested too deep to read (more than {max_depth} levels accepted)", path) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"unreadable {what} ({exc})", path) from None
    if _depth(value) > max_depth:
        raise DataError(f"{what} is nested {_depth(value)} levels deep, more than the {max_depth} accepted", path)
    return value


def check_output_file(path: str | os.PathLike, what: str) -> Path:
    """Before any work: whether a file can be written at `path` later -> DataError naming it when its folder
    does not exist (or is a file), or `path` is a folder. Returns the path."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise DataError(f"{what}: is a folder; give the file to write", path)
    if not parent.is_dir():
        problem = "is a file, not a folder" if parent.exists() else "does not exist (create it first)"
        raise DataError(f"{what}: the folder {parent} {problem}", path)
    return path
