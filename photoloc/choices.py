"""The named choices of photoloc's settings, in one light module (no imports): the command line builds its
parser from these without loading torch, OpenCV or ONNX Runtime, and the modules that act on them import
them from here (one place for each list).
"""

from __future__ import annotations

__all__ = ["BACKBONES", "DATASETS", "DESCRIPTOR_ENGINES", "ENGINES", "FEATURES", "FORMATS", "METHODS", "MOTIONS",
           "PRECISIONS", "REFINE_MODES", "STAGES"]

#: photoloc.models: the pose regressor's backbones
BACKBONES = ("resnet18", "resnet34", "resnet50", "googlenet", "efficientnet_lite0")

#: photoloc.export: ONNX precisions and the inference engines of photoloc.export.Localizer
PRECISIONS = ("fp32", "bf16", "int8")
ENGINES = ("auto", "eager", "bf16", "compile", "onnx", "onnx-int8")

#: photoloc.data.formats: the recording readers (each module has `recordings(root, options)`)
FORMATS = ("tum", "scannet", "nerfstudio", "rosbag")
#: photoloc.config data.dataset: the 7-Scenes layout, RobotCar, and the recording formats
DATASETS = ("7scenes", "robotcar") + FORMATS

#: photoloc.maploc.map.DescriptorModel: "onnx" (ONNX Runtime fp32) or "eager" (torch)
DESCRIPTOR_ENGINES = ("onnx", "eager")
#: photoloc.maploc.localizer: what produced a pose, best first.
STAGES = ("pnp+refine", "pnp", "prior+refine", "prior", "retrieval")
#: When the photometric refinement runs: never, only when PnP gave no pose (from the prior), or on every pose.
REFINE_MODES = ("off", "fallback", "always")

#: photoloc.maploc.tracker: the pose per frame, the prediction, the anchor's features
METHODS = ("flow", "features", "photometric")
MOTIONS = ("velocity", "constant")
FEATURES = ("sift", "orb", "xfeat")
