"""A disk cache of built inference engines (ONNX fp32 / int8 files), so that `photoloc localize`, the map
localizer's prior and `photoloc serve` export and quantise a model once, not on every start.

An entry is keyed by the SHA-256 of the model's weights and configuration (the content of the checkpoint's
model, so the same weights reached through another file or in memory hit the same entry), the engine and
its settings (precision, input size, opset, int8 format and tolerance, the calibration images' SHA-256) and
the versions of photoloc, torch, onnx, onnxscript and onnxruntime. It lives under the cache folder
($PHOTOLOC_CACHE, default ~/.cache/photoloc; photoloc.data.cache.default_cache_dir) as

    engines/<key>.onnx   the model, written atomically (photoloc.data.files.write_files_atomic)
    engines/<key>.json   {"format", "key", "sha256", "bytes"}: written after the model; the entry's commit

A hit is trusted only when the record parses, names the same key and the file's size and SHA-256 match it;
anything else (a truncated, flipped or half-written entry) is rebuilt, with a warning. An int8 model refused
at build time (photoloc.export.Int8Refused) is remembered as engines/<key>.refused.json, so the refusal is
not paid for again. PHOTOLOC_ENGINE_CACHE=0 turns the cache off (builds go to a temporary folder).

An entry may also be found by an alias, engines/<alias>.alias.json -> the entry's key: a key computed without
loading the network (e.g. the SHA-256 of the weights file it is built from), so a command that finds its
engine does not import torch at all (photoloc.maploc.map.DescriptorModel). The alias is only a shortcut: the
entry it names is checked as any other.

The cache is bounded: after each write the least recently used entries (a hit touches its record) are removed
until the engines take at most PHOTOLOC_ENGINE_CACHE_MB megabytes (default 1024); only files of this cache's
own naming and format are ever removed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import sys
import tempfile
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, TypeVar

from photoloc.data.files import write_files_atomic
from photoloc.errors import ConfigError, DataError

if TYPE_CHECKING:
    import torch

__all__ = ["CACHE_FORMAT", "OPSET", "engine_dir", "model_digest", "tensor_digest", "versions", "cached_build",
           "find_alias", "max_bytes", "entries", "ort_session"]

CACHE_FORMAT = 1
#: the ONNX opset every cached engine is exported with (photoloc.export)
OPSET = 18
T = TypeVar("T")
ENV_SWITCH = "PHOTOLOC_ENGINE_CACHE"
ENV_MAX_MB = "PHOTOLOC_ENGINE_CACHE_MB"
DEFAULT_MAX_MB = 1024.0
_ENTRY = re.compile(r"^[0-9a-f]{32}\.json$")  # an entry's record (its model: the same name, .onnx)
log = logging.getLogger(__name__)


def engine_dir() -> Path | None:
    """The engines folder of the cache, or None when PHOTOLOC_ENGINE_CACHE=0."""
    if os.environ.get(ENV_SWITCH, "1").strip().lower() in ("0", "false", "off", "no"):
        return None
    from photoloc.data.cache import default_cache_dir

    return default_cache_dir() / "engines"


def max_bytes() -> int:
    """The engines' size bound in bytes: PHOTOLOC_ENGINE_CACHE_MB (megabytes, > 0), default 1024."""
    text = os.environ.get(ENV_MAX_MB, "").strip()
    if not text:
        return int(DEFAULT_MAX_MB * 1e6)
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0 or value == float("inf"):
        raise ConfigError(f"{ENV_MAX_MB}={text!r}: must be a positive number of megabytes")
    return int(value * 1e6)


def model_digest(model: torch.nn.Module, prefixes: tuple[str, ...] | None = None,
                 config: Any = None) -> str:
    """SHA-256 over a model's state_dict (names, dtypes, shapes, bytes, in order) and its config() if it has one.

    prefixes: only the entries whose names start with one of these (the weights a part of the network uses);
    config: hashed instead of model.config() (what else that part's output depends on)."""
    import torch

    h = hashlib.sha256()
    if config is None:
        config = getattr(model, "config", None)
        config = config() if callable(config) else None
    h.update(json.dumps(config, sort_keys=True).encode())
    for name, tensor in model.state_dict().items():
        if prefixes is not None and not name.startswith(prefixes):
            continue
        t = tensor.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def tensor_digest(x: torch.Tensor | None) -> str | None:
    """SHA-256 of a tensor's dtype, shape and bytes (None for None)."""
    if x is None:
        return None
    import torch

    t = x.detach().cpu().contiguous()
    data = t.reshape(-1).view(torch.uint8).numpy().tobytes()
    return hashlib.sha256(f"{t.dtype}:{tuple(t.shape)};".encode() + data).hexdigest()


def versions() -> dict[str, str]:
    """The library versions an engine file depends on."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("photoloc", "torch", "timm", "torchvision", "onnx", "onnxscript", "onnxruntime"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "absent"
    return out


def _key_hex(key: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:32]


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _valid(onnx: Path, record: Path, key: dict[str, Any]) -> bool | None:
    """True: a whole entry for `key`; None: no entry; False: a damaged or foreign one."""
    if not record.exists() and not onnx.exists():
        return None
    try:
        meta = json.loads(record.read_text())
        return (meta.get("format") == CACHE_FORMAT and meta.get("key") == json.loads(json.dumps(key, default=str))
                and onnx.stat().st_size == meta.get("bytes") and _file_sha256(onnx) == meta.get("sha256"))
    except (OSError, ValueError, AttributeError):
        return False


def _full_key(key: dict[str, Any]) -> dict[str, Any]:
    return {"format": CACHE_FORMAT, **key, "versions": versions()}


def _touch(record: Path) -> None:
    """Mark an entry used now (its record's mtime orders the least recently used out)."""
    try:
        os.utime(record)
    except OSError:
        pass


def find_alias(alias: dict[str, Any]) -> Path | None:
    """The model file of the whole entry that `alias` (a key, versions added as for cached_build) names, or None
    (no alias, cache off, or the entry gone or damaged). A hit marks the entry used."""
    folder = engine_dir()
    if folder is None:
        return None
    full = _full_key(alias)
    path = folder / f"{_key_hex(full)}.alias.json"
    try:
        meta = json.loads(path.read_text())
        if meta.get("alias") != json.loads(json.dumps(full, default=str)):
            return None
        name, key = str(meta["target"]), meta["key"]
    except (OSError, ValueError, KeyError, AttributeError, TypeError):
        return None
    onnx, record = folder / f"{name}.onnx", folder / f"{name}.json"
    if not _ENTRY.match(record.name) or not _valid(onnx, record, key):
        return None
    _touch(record)
    log.info("engine cache hit (alias): %s", onnx)
    return onnx


def cached_build(key: dict[str, Any], build: Callable[[Path], Any], use: Callable[[Path], T],
                 refusal: type[Exception] | None = None, alias: dict[str, Any] | None = None) -> tuple[T, bool]:
    """The engine for `key`: (use(path of its file), hit).

    On a miss (or a damaged entry, rebuilt with a warning) `build(path)` writes the file at `path` (in a
    temporary folder) and it is copied into the cache atomically; then the least recently used entries beyond
    max_bytes() are removed. With the cache off or unwritable, `use` gets the temporary file, which is removed
    afterwards. `refusal`: an exception type with `.check` (photoloc.export.Int8Refused) that build may raise;
    it is remembered and raised again on the next call for the same key without building. `alias`: another
    key that find_alias will answer with this entry from now on."""
    key = _full_key(key)
    folder = engine_dir()
    name = _key_hex(key)
    if folder is not None:
        max_bytes()  # a bad bound is refused before the build, not after it
        onnx, record, refused = folder / f"{name}.onnx", folder / f"{name}.json", folder / f"{name}.refused.json"
        if refusal is not None and refused.is_file():
            try:
                remembered = json.loads(refused.read_text())
                same = remembered.get("key") == json.loads(json.dumps(key, default=str))
                message, check = str(remembered["message"]), remembered.get("check", {})
            except (OSError, ValueError, KeyError, AttributeError):
                same = False  # a damaged refusal record: build again
            if same:
                raise refusal(f"{message} (remembered by the engine cache: {refused})", check)
        state = _valid(onnx, record, key)
        if state:
            _touch(record)
            _write_alias(folder, alias, name, key)
            log.info("engine cache hit: %s", onnx)
            return use(onnx), True
        if state is False:
            warnings.warn(f"{onnx}: damaged engine cache entry (size or SHA-256 does not match its record); "
                          "rebuilding it", stacklevel=3)
    log.info("engine cache miss: building %s", key.get("engine", "an engine"))
    with tempfile.TemporaryDirectory(prefix="photoloc-engine-") as tmp:
        built = Path(tmp) / "model.onnx"
        try:
            build(built)
        except Exception as exc:
            if folder is not None and refusal is not None and isinstance(exc, refusal):
                _try_write(folder, {refused: json.dumps({"key": key, "message": str(exc),
                                                         "check": getattr(exc, "check", {})}, default=str).encode()})
            raise
        if folder is None:
            return use(built), False
        data = built.read_bytes()
        meta = {"format": CACHE_FORMAT, "key": key, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
        if _try_write(folder, {onnx: data}) and _try_write(folder, {record: json.dumps(meta, default=str).encode()}):
            _write_alias(folder, alias, name, key)
            prune(folder, keep=name)
            return use(onnx), False
        return use(built), False


def _write_alias(folder: Path, alias: dict[str, Any] | None, name: str, key: dict[str, Any]) -> None:
    if alias is None:
        return
    full = _full_key(alias)
    path = folder / f"{_key_hex(full)}.alias.json"
    record = {"format": CACHE_FORMAT, "alias": full, "target": name, "key": key}
    try:
        if json.loads(path.read_text()) == json.loads(json.dumps(record, default=str)):
            return
    except (OSError, ValueError):
        pass
    _try_write(folder, {path: json.dumps(record, default=str).encode()})


def entries(folder: Path | None = None) -> list[tuple[Path, int, float]]:
    """The whole entries of the cache: (record path, bytes of its model file, last use as a time stamp),
    least recently used first."""
    folder = engine_dir() if folder is None else folder
    out = []
    if folder is None or not folder.is_dir():
        return out
    for record in folder.iterdir():
        if not _ENTRY.match(record.name):
            continue
        try:
            meta = json.loads(record.read_text())
            if meta.get("format") != CACHE_FORMAT:
                continue
            out.append((record, int(record.with_suffix(".onnx").stat().st_size), record.stat().st_mtime))
        except (OSError, ValueError, AttributeError, TypeError):
            continue
    return sorted(out, key=lambda e: e[2])


def prune(folder: Path, keep: str | None = None, limit: int | None = None) -> list[Path]:
    """Remove the least recently used entries (model, record, and the aliases naming them) until the models
    take at most `limit` bytes (default max_bytes()); the entry named `keep` stays. Returns the removed models."""
    limit = max_bytes() if limit is None else limit
    listed = entries(folder)
    total = sum(size for _, size, _ in listed)
    removed = []
    for record, size, _ in listed:
        if total <= limit:
            break
        if record.stem == keep:
            continue
        onnx = record.with_suffix(".onnx")
        for path in (record, onnx):  # the record first: without it the model is never trusted
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                warnings.warn(f"engine cache: could not remove {path} ({exc})", stacklevel=3)
        removed.append(onnx)
        total -= size
    if removed:
        gone = {p.stem for p in removed}
        for path in folder.glob("*.alias.json"):
            try:
                if json.loads(path.read_text()).get("target") in gone:
                    path.unlink()
            except (OSError, ValueError, AttributeError):
                continue
        log.info("engine cache: removed %d least recently used entries (bound %.0f MB)", len(removed), limit / 1e6)
    return removed


def default_threads() -> int:
    """Intra-op threads of an ONNX Runtime session: torch's setting when torch is loaded (runtime.threads and
    torch.set_num_threads apply), else $OMP_NUM_THREADS, else the CPUs this process may run on."""
    if "torch" in sys.modules:
        return sys.modules["torch"].get_num_threads()
    text = os.environ.get("OMP_NUM_THREADS", "").strip()
    if text.isdigit() and int(text) > 0:
        return int(text)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def ort_session(path: str | os.PathLike | bytes, threads: int | None = None) -> Any:
    """An ONNX Runtime CPU session of an ONNX file (or its bytes), all graph optimisations, no spinning."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.intra_op_num_threads = threads or default_threads()
    options.inter_op_num_threads = 1
    # no busy-waiting between calls: on a shared CPU the spinning threads would slow whatever runs next
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(path if isinstance(path, bytes) else str(path), options,
                                providers=["CPUExecutionProvider"])


def _try_write(folder: Path, files: dict[Path, bytes]) -> bool:
    """Write into the cache; a cache that cannot be written (read-only, full) warns and is skipped."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        write_files_atomic(files, "an engine cache entry")
        return True
    except (OSError, DataError) as exc:
        warnings.warn(f"engine cache {folder} not written ({exc}); the engine is built again next time",
                      stacklevel=3)
        return False
