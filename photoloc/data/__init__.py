"""Stage 1 of the data's path: RGB-D recordings on disk -> training tensors.

Modules: camera (intrinsics, calibration, camera.json), images (the one colour-image reader of training,
eval and localize), sevenscenes (the 7-Scenes reader), depth (registration, resizing, sparsification,
point-cloud projection), cache (preprocessed frames), pairs (torch datasets of frames and (t-1, t) pairs),
robotcar (Oxford RobotCar traversals as downloaded: Bayer images, INS/VO poses, LIDAR depth), synth (synthetic
scenes in 7-Scenes layout, and RobotCar traversals).
This package imports nothing from the rest of photoloc except photoloc.errors.
"""
