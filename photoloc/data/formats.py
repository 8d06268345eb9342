"""The recorded-data formats as datasets: `--dataset tum | scannet | nerfstudio | rosbag` (photoloc.data.recording).

`open_dataset(data, split)` opens the FrameStore of a training config's data section (DataConfig) for one of
these formats; `find(data)` lists the format's Recordings (every frame, for `photoloc info` / `import`). The
recording folder (or bag) is data.root, or data.root/data.scene when a scene is named.

Poses: the recording's own (TUM groundtruth.txt, a bag's pose topic or /tf, ScanNet's / nerfstudio's files), or
with data.recording.poses=FILE a TUM trajectory (e.g. MAP/trajectory.txt of `photoloc map build --poses estimate`)
interpolated at each frame's timestamp (photoloc.data.recording.apply_pose_file). A recording with neither is read
with has_poses False: `photoloc info` describes it, the mapper estimates its poses, and open_dataset refuses it
(require_poses_of) for what needs poses (training, a map from given poses, an evaluation).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from photoloc.choices import FORMATS
from photoloc.data.recording import (
    Recording,
    RecordingStore,
    apply_pose_file,
    open_recordings,
    settings_from_config,
)
from photoloc.errors import ConfigError, DataError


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


def _recordings(d: dict) -> list[Recording]:
    """The format's recordings under the data folder, with data.recording.poses applied when given."""
    options, _ = settings_from_config(d)
    folder = data_folder(d)
    recordings = _reader(d.get("dataset", "")).recordings(folder, options)
    if options.poses:
        if len(recordings) > 1:
            raise ConfigError(f"data.recording.poses={options.poses!r} is one trajectory, {folder} holds "
                              f"{len(recordings)} recordings ({', '.join(r.name for r in recordings)}): name one "
                              "with --scene (data.scene)")
        recordings = [apply_pose_file(recordings[0], options.poses, options.gt_max_diff_s)]
    return recordings


def find(data: object) -> list[Recording]:
    """Every recording of the data section's format, with all its frames (poses or has_poses False)."""
    return _recordings(_as_dict(data))


def require_poses_of(recordings: list[Recording], dataset: str, what: str = "") -> None:
    """DataError naming the first recording without poses, with the way to estimate them (`what` needs them)."""
    for rec in recordings:
        if not rec.has_poses:
            need = f" ({what} needs them)" if what else ""
            raise DataError(f"{rec.name} has no poses{need}: build them with `photoloc map build "
                            f"--data {rec.folder} --dataset {dataset} --poses estimate --out MAP`, then give them "
                            "with data.recording.poses=MAP/trajectory.txt", rec.folder)


def open_dataset(data: object, split: str, progress: bool = True, native: bool = False,
                 require_poses: bool = True) -> RecordingStore:
    """The RecordingStore of `split` for a data section (DataConfig or dict) whose dataset is one of FORMATS;
    at data.width x data.height, or at the recordings' own colour size with native=True (map build).
    require_poses: a recording without poses is a DataError saying how to estimate them (require_poses_of);
    False gives the frames with identity placeholders and store.has_poses False (the mapper)."""
    d = _as_dict(data)
    options, settings = settings_from_config(d)
    folder = data_folder(d)
    recordings = _recordings(d)
    if require_poses:
        require_poses_of(recordings, d.get("dataset", ""))
    if native:
        w, h = recordings[0].intrinsics.size
        settings = dataclasses.replace(settings, width=w, height=h)
    train, test = d.get("train_split") or "train", d.get("val_split") or "test"
    name = {"train": train, "test": test}.get(split, split)
    hint = f", i.e. depth_factor {1.0 / recordings[0].depth_scale:g} units per metre"
    return open_recordings(recordings, name, options, settings, scene=folder.name, scene_dir=folder,
                           cache_dir=d.get("cache_dir"), use_cache=bool(d.get("use_cache", True)),
                           progress=progress, factor_hint=hint)
