"""Writers of test data that no user needs: photoloc frames as ROS 1 / ROS 2 bags (write_bag) and as a RealSense
SDK recording (write_realsense_bag), for the tests and benchmarks of the readers (photoloc.data.rosbag); a small
synthetic room with its map (room_map), for the tests of the localizer, the tracker and the service; the service
served in a thread on a free loopback port (ThreadServer), for its tests and benchmarks."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from photoloc.data.rosbag import COLOR_ENCODINGS, COMPRESSED, COMPRESSED_DEPTH_PNG, IMAGE, INFO, TF

__all__ = ["ThreadServer", "room_map", "write_bag", "write_realsense_bag"]


def room_map(folder: str | os.PathLike, width: int, height: int, frames: int, every: int = 2):
    """A synthetic room (photoloc.data.synth, seed 0: 2 sequences of `frames` frames at width x height, the second
    the test split) written to FOLDER/data/room, its training frames stored (FOLDER/cache) and mapped with every
    `every`-th frame a keyframe (FOLDER/room.map) -> (scene root FOLDER/data, training FrameStore, Map)."""
    from photoloc.data.cache import FrameStore
    from photoloc.data.frames import FrameSettings
    from photoloc.data.synth import SynthConfig, write_scene
    from photoloc.maploc import MapConfig, build_map

    folder = Path(folder)
    write_scene(folder / "data", "room", SynthConfig(width=width, height=height, sequences=2, frames=frames,
                                                     test_sequences=(2,)), seed=0)
    store = FrameStore.open(folder / "data", "room", "train", FrameSettings(width, height),
                            cache_dir=folder / "cache", progress=False)
    return folder / "data", store, build_map(store, folder / "room.map", MapConfig(every=every), progress=False)


class ThreadServer:
    """uvicorn serving `app` (photoloc.serve.create_app) in a daemon thread on a free 127.0.0.1 port, with the
    service's own settings (photoloc.serve.server.uvicorn_config); .port, .url; stop() shuts it down (graceful
    within graceful_s). keep_alive_s: uvicorn's timeout_keep_alive instead of the service's (a quick test)."""

    def __init__(self, app, options, log_level: str = "warning", graceful_s: float = 5.0,
                 keep_alive_s: float | None = None, start_s: float = 30.0):
        import threading
        import time

        import uvicorn

        from photoloc.serve.server import bind, uvicorn_config

        sock = bind("127.0.0.1", 0)
        self.port = sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn_config(app, options, log_level=log_level, graceful_s=graceful_s)
        if keep_alive_s is not None:
            config.timeout_keep_alive = keep_alive_s
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]}, daemon=True)
        self.thread.start()
        deadline = time.time() + start_s
        while not self.server.started:
            if time.time() > deadline or not self.thread.is_alive():
                raise RuntimeError("the server did not start")
            time.sleep(0.05)

    def stop(self, within_s: float = 15.0) -> None:
        self.server.should_exit = True
        self.thread.join(within_s)
        if self.thread.is_alive():
            raise RuntimeError(f"the server did not stop within {within_s:g} s")


def _ns(t: float) -> tuple[int, int]:
    total = int(round(t * 1e9))
    return total // 10**9, total % 10**9


def write_bag(path: str | os.PathLike, images: list[np.ndarray], depths_m: list[np.ndarray], poses: np.ndarray,
              K: np.ndarray, stamps: np.ndarray, *, ros2: bool = False, storage: str = "sqlite3",
              color: str = "rgb8", depth: str = "16UC1", poses_as: str | None = "pose",
              distortion: tuple[float, ...] | None = None, frame_id: str = "camera_color_optical_frame",
              world: str = "map", base_T_camera: np.ndarray | None = None, extra_mono: bool = False) -> Path:
    """Write frames as a bag (ROS 1 `.bag`, or with ros2 a ROS 2 folder, storage "sqlite3" | "mcap").

    images: HxWx3 uint8 RGB; depths_m: HxW float metres (0 = none); poses: Nx4x4 camera-to-world; K 3x3 at HxW;
    stamps: N s (header stamps and log times). Topics: /camera/color/image_raw (color "rgb8" | "bgr8" | "rgba8" |
    "bgra8" | "mono8": Image; "jpeg" | "png": CompressedImage at .../compressed; None: none), with extra_mono also
    /camera/color/image_mono (mono8), /camera/depth/image_raw (depth "16UC1" mm | "32FC1" m with NaN for none;
    another string: a CompressedImage of that format at .../compressedDepth, "png" meaning "16UC1; compressedDepth
    png"), /camera/color/camera_info (plumb_bob `distortion`), poses_as "pose" (/camera/pose PoseStamped),
    "odometry" (/odom nav_msgs/Odometry), "tf" (/tf world -> base_link at every stamp, /tf_static base_link ->
    frame_id = base_T_camera) or None. A non-finite pose is written as NaN fields."""
    import cv2
    from rosbags.typesys import Stores, get_typestore
    from scipy.spatial.transform import Rotation

    path = Path(path)
    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    if TF not in store.types:  # not in rosbags' noetic store; its definition as in ROS 1's tf2_msgs
        from rosbags.typesys import get_types_from_msg

        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF))
    T = store.types
    serialize = store.serialize_cdr if ros2 else store.serialize_ros1
    if ros2:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if storage == "mcap" else
                        StoragePlugin.SQLITE3)
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)

    def header(t: float, frame: str, seq: int = 0):
        sec, nsec = _ns(t)
        kw = {"stamp": T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), "frame_id": frame}
        return T["std_msgs/msg/Header"](**kw) if ros2 else T["std_msgs/msg/Header"](seq=seq, **kw)

    def pose_fields(m: np.ndarray, transform: bool):
        q = Rotation.from_matrix(m[:3, :3]).as_quat() if np.all(np.isfinite(m)) else np.full(4, np.nan)  # x y z w
        vec = T["geometry_msgs/msg/Vector3" if transform else "geometry_msgs/msg/Point"](*m[:3, 3])
        quat = T["geometry_msgs/msg/Quaternion"](*q)
        return T["geometry_msgs/msg/Transform"](vec, quat) if transform else T["geometry_msgs/msg/Pose"](vec, quat)

    def image(t, h, w, enc, data, step, frame, seq):
        return T[IMAGE](header=header(t, frame, seq), height=h, width=w, encoding=enc, is_bigendian=0, step=step,
                        data=np.ascontiguousarray(data).reshape(-1).view(np.uint8))

    base_T_camera = np.eye(4) if base_T_camera is None else np.asarray(base_T_camera, np.float64)
    with writer:
        conns: dict[str, object] = {}

        def put(topic: str, msgtype: str, msg, t: float) -> None:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conns[topic], int(round(t * 1e9)), serialize(msg, msgtype))

        h, w = images[0].shape[:2]
        if poses_as == "tf":
            static = T["geometry_msgs/msg/TransformStamped"](header(float(stamps[0]), "base_link"), frame_id,
                                                             pose_fields(base_T_camera, True))
            put("/tf_static", TF, T[TF]([static]), float(stamps[0]))
        for i, (rgb, dep, pose, t) in enumerate(zip(images, depths_m, poses, stamps)):
            t = float(t)
            if color is None:
                pass
            elif color in ("jpeg", "png"):
                ok, enc = cv2.imencode(".jpg" if color == "jpeg" else ".png", np.ascontiguousarray(rgb[..., ::-1]))
                put("/camera/color/image_raw/compressed", COMPRESSED,
                    T[COMPRESSED](header(t, frame_id, i), color, enc.reshape(-1)), t)
            else:
                channels, order = COLOR_ENCODINGS[color]
                pix = rgb[..., [order.index(c) for c in range(3)]] if channels >= 3 else rgb[..., :1]
                if channels == 4:
                    pix = np.concatenate([pix, np.full((h, w, 1), 255, np.uint8)], axis=2)
                put("/camera/color/image_raw", IMAGE, image(t, h, w, color, pix, w * channels, frame_id, i), t)
            if extra_mono:
                put("/camera/color/image_mono", IMAGE, image(t, h, w, "mono8", cv2.cvtColor(
                    np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY), w, frame_id, i), t)
            dep = np.asarray(dep, np.float64)
            if depth == "32FC1":
                put("/camera/depth/image_raw", IMAGE, image(t, *dep.shape, "32FC1", np.where(
                    dep > 0, dep, np.nan).astype("<f4"), dep.shape[1] * 4, frame_id, i), t)
            else:
                mm = np.round(dep * 1000).astype("<u2")
                if depth == "16UC1":
                    put("/camera/depth/image_raw", IMAGE, image(t, *dep.shape, depth, mm, dep.shape[1] * 2,
                                                                frame_id, i), t)
                else:
                    ok, enc = cv2.imencode(".png", mm)
                    data = np.concatenate([np.zeros(12, np.uint8), enc.reshape(-1)])
                    put("/camera/depth/image_raw/compressedDepth", COMPRESSED, T[COMPRESSED](header(
                        t, frame_id, i), COMPRESSED_DEPTH_PNG if depth == "png" else depth, data), t)
            d = list(distortion or (0.0,) * 5)
            k, r = np.asarray(K, np.float64).reshape(-1), np.eye(3).reshape(-1)
            p = np.hstack([np.asarray(K, np.float64), np.zeros((3, 1))]).reshape(-1)
            roi = T["sensor_msgs/msg/RegionOfInterest"](0, 0, 0, 0, False)
            put("/camera/color/camera_info", INFO, T[INFO](header(t, frame_id, i), h, w, "plumb_bob",
                                                            np.asarray(d, np.float64), k, r, p, 0, 0, roi), t)
            if poses_as == "pose":
                put("/camera/pose", "geometry_msgs/msg/PoseStamped",
                    T["geometry_msgs/msg/PoseStamped"](header(t, world, i), pose_fields(pose, False)), t)
            elif poses_as == "odometry":
                cov = T["geometry_msgs/msg/PoseWithCovariance"](pose_fields(pose, False), np.zeros(36))
                twist = T["geometry_msgs/msg/TwistWithCovariance"](T["geometry_msgs/msg/Twist"](
                    T["geometry_msgs/msg/Vector3"](0, 0, 0), T["geometry_msgs/msg/Vector3"](0, 0, 0)), np.zeros(36))
                put("/odom", "nav_msgs/msg/Odometry", T["nav_msgs/msg/Odometry"](header(t, world, i), frame_id, cov,
                                                                                  twist), t)
            elif poses_as == "tf":
                moving = T["geometry_msgs/msg/TransformStamped"](header(t, world, i), "base_link", pose_fields(
                    pose @ np.linalg.inv(base_T_camera), True))
                put("/tf", TF, T[TF]([moving]), t)
    return path


def write_realsense_bag(path: str | os.PathLike, images: list[np.ndarray], color_stamps: np.ndarray,
                        K_color: np.ndarray, depth_units: list[np.ndarray], depth_stamps: np.ndarray,
                        K_depth: np.ndarray, depth_to_color: np.ndarray, *, depth_unit_m: float = 1e-3,
                        fps: tuple[int, int] = (30, 30), color_distortion: tuple[float, ...] | None = None,
                        infrared: bool = False, extrinsics: bool = True) -> Path:
    """Write a ROS 1 bag in the RealSense SDK's layout (what realsense-viewer / rs-record write, file version 3),
    for tests: /device_0/info (Name), per stream /device_0/sensor_S/<Stream>_N/{info (realsense_msgs/StreamInfo),
    info/camera_info ("Brown Conrady"), tf/0 (geometry_msgs/Transform: the extrinsics from the depth stream, the
    reference, to this stream: p_stream = R p_depth + t), image/data}, the depth sensor's option/Depth Units/value.

    images: HxWx3 uint8 RGB (rgb8) at color_stamps (s); depth_units: hxw uint16 (mono16) in the depth camera at
    depth_stamps; K_color / K_depth 3x3 at those sizes; depth_to_color 4x4 (X_color = T X_depth); fps (colour,
    depth) as StreamInfo says; with `infrared` also an Infrared_1 mono8 stream (the depth images' size)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    from scipy.spatial.transform import Rotation

    path = Path(path)
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg("uint32 fps\nstring encoding\nbool is_recommended",
                                      "realsense_msgs/msg/StreamInfo"))
    T = store.types

    def header(t: float, seq: int):
        sec, nsec = _ns(t)
        return T["std_msgs/msg/Header"](seq=seq, stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                        frame_id="0")

    def info(K: np.ndarray, w: int, h: int, dist):
        roi = T["sensor_msgs/msg/RegionOfInterest"](0, 0, 0, 0, False)
        return T[INFO](header(0.0, 0), h, w, "Brown Conrady", np.asarray(list(dist or (0.0,) * 5), np.float64),
                       np.asarray(K, np.float64).reshape(-1), np.zeros(9), np.zeros(12), 0, 0, roi)

    def transform(m: np.ndarray):
        q = Rotation.from_matrix(m[:3, :3]).as_quat()
        return T["geometry_msgs/msg/Transform"](T["geometry_msgs/msg/Vector3"](*m[:3, 3]),
                                                T["geometry_msgs/msg/Quaternion"](*q))

    h, w = images[0].shape[:2]
    hd, wd = depth_units[0].shape
    streams = [("/device_0/sensor_0/Depth_0", "mono16", fps[1], K_depth, wd, hd, None, np.eye(4)),
               ("/device_0/sensor_1/Color_0", "rgb8", fps[0], K_color, w, h, color_distortion,
                np.asarray(depth_to_color, np.float64))]
    if infrared:
        streams.append(("/device_0/sensor_0/Infrared_1", "mono8", fps[1], K_depth, wd, hd, None, np.eye(4)))
    with Writer(path) as writer:
        conns: dict[str, object] = {}

        def put(topic: str, msgtype: str, msg, t_ns: int) -> None:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conns[topic], t_ns, store.serialize_ros1(msg, msgtype))

        put("/file_version", "std_msgs/msg/UInt32", T["std_msgs/msg/UInt32"](3), 1)
        put("/device_0/info", "diagnostic_msgs/msg/KeyValue", T["diagnostic_msgs/msg/KeyValue"]("Name", "Test D435"), 1)
        for stream, enc, rate, K, sw, sh, dist, ext in streams:
            put(f"{stream}/info", "realsense_msgs/msg/StreamInfo", T["realsense_msgs/msg/StreamInfo"](rate, enc, False),
                1)
            put(f"{stream}/info/camera_info", INFO, info(K, sw, sh, dist), 1)
            if extrinsics:
                put(f"{stream}/tf/0", "geometry_msgs/msg/Transform", transform(ext), 1)
        put("/device_0/sensor_0/option/Depth Units/value", "std_msgs/msg/Float32",
            T["std_msgs/msg/Float32"](float(depth_unit_m)), 1)
        t0 = float(min(np.min(color_stamps), np.min(depth_stamps)))
        events = [(float(t), 0, i) for i, t in enumerate(color_stamps)] + [(float(t), 1, j)
                                                                           for j, t in enumerate(depth_stamps)]
        for t, kind, i in sorted(events):
            t_ns = int(round((t - t0) * 1e9)) + 1000
            if kind == 0:
                data = np.ascontiguousarray(images[i], np.uint8)
                put("/device_0/sensor_1/Color_0/image/data", IMAGE, T[IMAGE](header(t, i), h, w, "rgb8", 0, w * 3,
                                                                             data.reshape(-1)), t_ns)
            else:
                data = np.ascontiguousarray(depth_units[i], "<u2")
                put("/device_0/sensor_0/Depth_0/image/data", IMAGE, T[IMAGE](
                    header(t, i), hd, wd, "mono16", 0, wd * 2, data.reshape(-1).view(np.uint8)), t_ns)
                if infrared:
                    ir = (data >> 8).astype(np.uint8)
                    put("/device_0/sensor_0/Infrared_1/image/data", IMAGE, T[IMAGE](
                        header(t, i), hd, wd, "mono8", 0, wd, ir.reshape(-1)), t_ns)
    return path
