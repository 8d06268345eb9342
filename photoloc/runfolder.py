"""A training run folder: its layout, the lock held by the training process, and its logs.

    RUN/.lock               flock'ed by the training process from its first moment (released at exit, also
                            after a crash: the kernel drops the lock with the process); holds the owner's pid
    RUN/config.yaml         the resolved config
    RUN/checkpoints/        last.pt, final.pt (photoloc.checkpoint)
    RUN/log.csv, val.csv    one row per logged step / validation; on resume they continue from the
                            checkpoint's step (rows after it are dropped)
    RUN/tensorboard/, eval/

Writes that fail on a full disk raise DataError naming the file and the free space; a failed CSV append is cut
back so the file stays whole.
"""

from __future__ import annotations

import csv
import errno
import fcntl
import io
import os
import shutil
import threading
from pathlib import Path

from photoloc.checkpoint import write_atomic
from photoloc.data.files import format_bytes, free_bytes
from photoloc.errors import ConfigError, DataError

__all__ = ["RunLock", "RunLogs", "RUN_FILES", "has_run", "remove_run", "remove_temporaries"]

#: What a run writes into its folder (removed by `remove_run` for train --overwrite).
RUN_FILES = ("config.yaml", "checkpoints", "log.csv", "val.csv", "tensorboard", "eval")


def has_run(out: Path) -> bool:
    """Whether `out` holds (part of) a training run."""
    return any((out / name).exists() for name in ("config.yaml", "checkpoints", "log.csv"))


def remove_run(out: Path) -> None:
    """Delete the files a run wrote (RUN_FILES) and nothing else."""
    for name in RUN_FILES:
        path = out / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def remove_temporaries(out: Path) -> list[Path]:
    """Delete the temporary files of writes a killed process never finished (`.NAME.tmp-PID`; `NAME.tmp` of
    photoloc versions before the run lock)."""
    removed = []
    for folder in (out, out / "checkpoints"):
        if folder.is_dir():
            for path in [*folder.glob(".*.tmp-*"), *folder.glob("*.pt.tmp")]:
                path.unlink(missing_ok=True)
                removed.append(path)
    return removed


class RunLock:
    """An exclusive, non-blocking flock on RUN/.lock for the life of the training process."""

    def __init__(self, out: Path):
        self.path = Path(out) / ".lock"
        self._fd: int | None = None

    def acquire(self) -> "RunLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise ConfigError(f"{self.path.parent}: another photoloc training (pid {owner}) is using this run "
                                  f"folder; wait for it to end or use another --out") from None
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _full_disk(path: Path, exc: OSError, what: str) -> DataError:
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        free = free_bytes(path)  # the file system of `path` itself (RUN/tensorboard may be another mount)
        have = f"{format_bytes(free)} free; " if free is not None else ""
        return DataError(f"cannot write the {what}: no space left on the device ({have}a few MB more are "
                         "needed); free some space and resume the run", path)
    return DataError(f"cannot write the {what}: {exc.strerror or exc}", path)


def _quiet_tensorboard_thread() -> None:
    """TensorBoard's writer thread stores its OSError for the next call (where RunLogs raises it as a DataError)
    and then re-raises it, which prints a second, raw traceback: keep that one off stderr."""
    previous = threading.excepthook
    if getattr(previous, "photoloc_tensorboard", False):
        return

    def hook(args: threading.ExceptHookArgs) -> None:
        if not (type(args.thread).__name__ == "_AsyncWriterThread" and isinstance(args.exc_value, OSError)):
            previous(args)

    hook.photoloc_tensorboard = True  # type: ignore[attr-defined]
    threading.excepthook = hook


class RunLogs:
    """log.csv / val.csv rows and TensorBoard scalars of a run (rank 0 only; `enabled=False` elsewhere)."""

    def __init__(self, out: Path, enabled: bool, tensorboard: bool = True):
        self.out, self.enabled, self.tb = Path(out), enabled, None
        self._tensorboard = tensorboard and enabled

    def _writer(self):
        if self.tb is None and self._tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            _quiet_tensorboard_thread()
            try:
                self.tb = SummaryWriter(str(self.out / "tensorboard"))
            except OSError as exc:
                raise _full_disk(self.out / "tensorboard", exc, "TensorBoard events") from None
        return self.tb

    def continue_from(self, step: int) -> None:
        """Keep the rows with step <= `step` (what the checkpoint the run resumes from had logged), drop the rest."""
        if not self.enabled:
            return
        for name in ("log.csv", "val.csv"):
            path = self.out / name
            if not path.exists():
                continue
            with open(path, newline="") as f:
                reader = csv.reader(f)
                rows = list(reader)
            if not rows:
                continue
            header, body = rows[0], rows[1:]
            if "step" not in header:
                raise DataError(f"no 'step' column in its header {header}; not a photoloc log (move it away)", path)
            col = header.index("step")
            try:
                kept = [r for r in body if int(r[col]) <= step]
            except (ValueError, IndexError):
                raise DataError("a row without an integer step; the file is damaged (move it away)", path) from None
            if len(kept) != len(body):
                text = io.StringIO()
                csv.writer(text).writerows([header, *kept])
                write_atomic(path, text.getvalue().encode(), what=name)

    def _append(self, name: str, row: dict) -> None:
        path = self.out / name
        keys = list(row)
        if path.exists() and path.stat().st_size > 0:
            with open(path, newline="") as f:
                header = next(csv.reader(f), [])
            if header != keys:
                raise DataError(f"its columns {header} differ from this run's {keys} (a log of another run?); "
                                f"move it away and resume", path)
            new = False
        else:
            new = True
        size = path.stat().st_size if path.exists() else 0
        try:
            with open(path, "a", newline="") as f:
                w = csv.DictWriter(f, fieldnames=keys)
                if new:
                    w.writeheader()
                w.writerow(row)
                f.flush()
        except OSError as exc:
            try:  # cut a partial row back off
                with open(path, "r+b") as f:
                    f.truncate(size)
            except OSError:
                pass
            raise _full_disk(path, exc, name) from None

    def _scalars(self, prefix: str, row: dict) -> None:
        tb = self._writer()
        if tb is None:
            return
        try:
            for k, v in row.items():
                if k not in ("epoch", "step"):
                    tb.add_scalar(f"{prefix}/{k}", v, row["step"])
            if prefix == "val":
                tb.flush()
        except OSError as exc:  # the writer thread's error surfaces on the next call
            raise _full_disk(self.out / "tensorboard", exc, "TensorBoard events") from None

    def step(self, row: dict) -> None:
        if self.enabled:
            self._append("log.csv", row)
            self._scalars("train", row)

    def val(self, row: dict) -> None:
        if self.enabled:
            self._append("val.csv", row)
            self._scalars("val", row)

    def close(self) -> None:
        if self.tb is not None:
            try:
                self.tb.close()
            except OSError:
                pass
            self.tb = None
