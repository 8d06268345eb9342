"""Mapping without poses (issue 26): an RGB-D recording -> every frame's camera-to-world pose, a photoloc map,
MAP/trajectory.txt and a report. mapper: the Mapper (front end -> photometric edges -> loops -> pose graph ->
bundle adjustment -> every frame); frontend: keyframes, KLT / SIFT + PnP through the depth; graph: GTSAM's pose
graph and bundle adjustment; output: the map folder, trajectory, report and plot."""

from photoloc.mapping.mapper import Mapper, MapperConfig, MappingResult
from photoloc.mapping.output import map_and_write, write_mapping

__all__ = ["Mapper", "MapperConfig", "MappingResult", "map_and_write", "write_mapping"]
