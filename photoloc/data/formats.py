"""The recorded-data formats as datasets: `--dataset tum | scannet | nerfstudio | rosbag` (photoloc.data.recording).

`open_dataset(data, split)` opens the FrameStore of a training config's data section (DataConfig) for one of
these formats; `find(data)` lists the format's Recordings (every frame, for `photoloc info` / `import`). The
recording folder (or bag) is data.root, or data.root/data.scene when a scene is named.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from photoloc.choices import FORMATS
from photoloc.data.recording import Recording, RecordingStore, open_recordings, settings_from_config
from photoloc.errors import ConfigError


def _reader(name: str):
    if name == "tum":
        from photoloc.data import tum

        return tum
    if name == "scannet":
        from photoloc.data import scannet

        return scannet
    if name == "nerfstudio":
        from photoloc.data import nerfstudio

        return nerfstudio
    if name == "rosbag":
        from photoloc.data import rosbag

        return rosbag
    raise ConfigError(f"unknown recording format {name!r} (one of {', '.join(FORMATS)})")


def _as_dict(data: object) -> dict:
    return dataclasses.asdict(data) if dataclasses.is_dataclass(data) else dict(data or {})


def data_folder(data: object) -> Path:
    """The recording (or folder of recordings) a data section names: data.root[/data.scene]."""
    d = _as_dict(data)
    if not d.get("root"):
        raise ConfigError("data.root must be set (--data FOLDER: the recording, or a folder of recordings)")
    root = Path(d["root"]).absolute()
    return root / d["scene"] if d.get("scene") else root


def find(data: object) -> list[Recording]:
    """Every recording of the data section's format, with all its frames."""
    d = _as_dict(data)
    options, _ = settings_from_config(d)
    return _reader(d.get("dataset", "")).recordings(data_folder(d), options)


def open_dataset(data: object, split: str, progress: bool = True, native: bool = False) -> RecordingStore:
    """The RecordingStore of `split` for a data section (DataConfig or dict) whose dataset is one of FORMATS;
    at data.width x data.height, or at the recordings' own colour size with native=True (map build)."""
    d = _as_dict(data)
    reader = _reader(d.get("dataset", ""))
    options, settings = settings_from_config(d)
    folder = data_folder(d)
    recordings = reader.recordings(folder, options)
    if native:
        w, h = recordings[0].intrinsics.size
        settings = dataclasses.replace(settings, width=w, height=h)
    train, test = d.get("train_split") or "train", d.get("val_split") or "test"
    name = {"train": train, "test": test}.get(split, split)
    hint = f", i.e. depth_factor {1.0 / recordings[0].depth_scale:g} units per metre"
    return open_recordings(recordings, name, options, settings, scene=folder.name, scene_dir=folder,
                           cache_dir=d.get("cache_dir"), use_cache=bool(d.get("use_cache", True)),
                           progress=progress, factor_hint=hint)
