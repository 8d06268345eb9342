"""Map-based localization: an RGB-D map of keyframes (photoloc.maploc.map), local features
(features), the localizer pipeline prior -> retrieval -> matching -> PnP -> photometric refinement
(localizer, refine), its evaluation (evaluate), and the tracker of a camera stream (tracker, stream).
See docs/maploc.md.

The names below are loaded on first use (PEP 562), so importing one submodule (e.g. the localizer for
`photoloc localize --map`) does not load the others (the tracker)."""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {"FeatureConfig": "features", "LocalizerConfig": "localizer", "LocalizeResult": "localizer",
          "MapLocalizer": "localizer", "Map": "map", "MapConfig": "map", "build_map": "map",
          "build_scene_map": "map", "Tracker": "tracker", "TrackerConfig": "tracker", "TrackResult": "tracker"}

__all__ = ["FeatureConfig", "LocalizeResult", "LocalizerConfig", "Map", "MapConfig", "MapLocalizer", "TrackResult",
           "Tracker", "TrackerConfig", "build_map", "build_scene_map"]


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'photoloc.maploc' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"photoloc.maploc.{_WHERE[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
