"""ROS 1 bags (`.bag`) and ROS 2 bags (a folder with metadata.yaml: sqlite3 `.db3` or `.mcap`) as a dataset:
`--dataset rosbag` (docs/data.md). Read with the `rosbags` package (rosbags.highlevel.AnyReader; no ROS install).

What is read (topics by `data.recording.*`, or found by message type when there is exactly one candidate):

    colour   sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or CompressedImage (jpeg, png)
    depth    sensor_msgs/Image 16UC1 / mono16 (millimetres) or 32FC1 (metres, NaN = no data), or a
             CompressedImage "16UC1; compressedDepth png" (image_transport's 12-byte header + 16-bit PNG);
             registered to the colour image (1:1 pixels; another size is resized to it, as ScanNet's)
    camera   sensor_msgs/CameraInfo: K, D with distortion_model plumb_bob (k1 k2 p1 p2 k3, undistorted with
             OpenCV as the other readers do) or rational_polynomial whose extra terms are 0; or
             data.recording.calibration ("fx fy cx cy [k1 k2 p1 p2 k3]", a TUM name, a camera.json)
    poses    camera-to-world of the colour camera's optical frame (x right, y down, z forward, metres) from
             - a geometry_msgs/PoseStamped, PoseWithCovarianceStamped, TransformStamped or nav_msgs/Odometry
               topic (taken as the colour camera's pose in the header's frame), or
             - /tf (+ /tf_static) between tf_parent (the world) and tf_child (default: the colour images'
               frame_id): the chain of transforms through the tree, each edge interpolated, or
             - a TUM trajectory file (pose_file, or `<bag>-groundtruth.txt` beside the bag as TUM distributes)

Times are the messages' header stamps (s). Colour and depth are paired by photoloc.data.tum.associate (the TUM
rule, max_diff_s / offset_s); the poses are interpolated at each colour stamp by photoloc.data.tum.interpolate_poses
(linear + Slerp, a sample within gt_max_diff_s on both sides). Skipped and counted: colour messages with a
repeated stamp, without depth, without a pose; pose samples with NaN or a non-unit quaternion are dropped and
counted. DataError naming the bag (and topic): a missing/unreadable bag, an asked topic it lacks (its topics are
listed), no colour topic, a depth or colour encoding not listed above, poses that never overlap the images.

Frames stay in the bag: listing reads every colour/depth message once for its stamp; the store's BagFrames
decodes frame i when the cache is built (a forward cursor per topic: one sequential pass when frames are asked
in order, a restart at the message's time otherwise). The cache key holds the bag files' size and mtime, the
topics and the message indices, so another bag or other topics never reuse a stale entry.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import os
import re
import threading
import weakref
from pathlib import Path

import numpy as np

from photoloc.data.camera import Intrinsics
from photoloc.data.images import read_depth_png
from photoloc.data.recording import Recording, RecordingSettings, find_folders
from photoloc.errors import ConfigError, DataError

__all__ = ["recordings", "read_bag", "find_bags", "BagFrames", "COLOR_ENCODINGS", "DEPTH_ENCODINGS",
           "POSE_TYPES"]

IMAGE, COMPRESSED, INFO = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
#: colour Image encodings -> (channels, channel order giving RGB)
COLOR_ENCODINGS = {"rgb8": (3, [0, 1, 2]), "bgr8": (3, [2, 1, 0]), "rgba8": (4, [0, 1, 2]), "bgra8": (4, [2, 1, 0]),
                   "mono8": (1, [0, 0, 0])}
#: depth Image encodings -> (numpy little-endian dtype, metres per unit)
DEPTH_ENCODINGS = {"16UC1": ("<u2", 1e-3), "mono16": ("<u2", 1e-3), "32FC1": ("<f4", 1.0)}
COMPRESSED_DEPTH_PNG = "16UC1; compressedDepth png"  #: the one compressedDepth format read (mm in a 16-bit PNG)
#: pose message types -> how to reach the geometry_msgs/Pose (or Transform) in it
POSE_TYPES = {"geometry_msgs/msg/PoseStamped": ("pose",), "geometry_msgs/msg/PoseWithCovarianceStamped":
              ("pose", "pose"), "nav_msgs/msg/Odometry": ("pose", "pose"),
              "geometry_msgs/msg/TransformStamped": ("transform",)}


# --- opening ----------------------------------------------------------------------------------------------
def _is_bag(path: Path) -> bool:
    return (path.is_file() and path.suffix == ".bag") or (path.is_dir() and (path / "metadata.yaml").is_file())


def find_bags(root: str | os.PathLike) -> list[Path]:
    """ROOT when it is a bag (a `.bag` file or a ROS 2 bag folder with metadata.yaml), else the bags in it (sorted).
    DataError naming ROOT when it is absent or holds none."""
    root = Path(root).absolute()
    if root.suffix == ".bag" and not root.exists():
        raise DataError("bag not found", root)
    return find_folders(root, _is_bag, "ROS bag (a .bag file or a folder with metadata.yaml)")


@functools.lru_cache(maxsize=1)
def _default_typestore():
    """rosbags' latest ROS 2 message definitions, for bags that embed none (built once: ~0.1 s)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.LATEST)


def _open_reader(path: Path):
    from rosbags.highlevel import AnyReader

    try:
        reader = AnyReader([path], default_typestore=_default_typestore())
        reader.open()
    except FileNotFoundError:
        raise DataError("bag not found", path) from None
    except Exception as exc:  # rosbags raises its own errors (and OSError, sqlite3, yaml) for a damaged bag
        raise DataError(f"cannot read the bag ({type(exc).__name__}: {exc})", path) from None
    return reader


def _sources(path: Path) -> list[Path]:
    """The files a bag is made of (for the cache key): the .bag, or the ROS 2 folder's files."""
    return [path] if path.is_file() else sorted(p for p in path.iterdir() if p.is_file())


def _topics_text(topics: dict) -> str:
    return "; ".join(f"{name} ({info.msgtype}, {info.msgcount} messages)" for name, info in sorted(topics.items()))


def _deserialize(reader, raw: bytes, msgtype: str, bag: Path, topic: str):
    try:
        return reader.deserialize(raw, msgtype)
    except Exception as exc:
        raise DataError(f"topic {topic}: cannot decode a {msgtype} message ({exc})", bag) from None


def _stamp(msg) -> float:
    return float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)


# --- decoding one image message --------------------------------------------------------------------------
def _rows(msg, dtype: str, channels: int, where: str) -> np.ndarray:
    """An Image message's pixels as an HxWxC view of `dtype` (row stride `step` honoured, byte order as sent)."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    data = np.asarray(msg.data, dtype=np.uint8)
    row = w * channels * dt.itemsize
    if h <= 0 or w <= 0 or step < row or data.size < step * h:
        raise DataError(f"{where}: {w}x{h} {msg.encoding} image with step {step} holds {data.size} bytes")
    rows = data[: step * h].reshape(h, step)[:, :row]
    return (rows if rows.flags.c_contiguous or dt.itemsize == 1 else np.ascontiguousarray(rows)).view(dt).reshape(
        h, w, channels)


#: OpenCV conversions of the colour encodings to RGB (None: already RGB)
_TO_RGB = {"rgb8": None, "bgr8": "COLOR_BGR2RGB", "rgba8": "COLOR_RGBA2RGB", "bgra8": "COLOR_BGRA2RGB",
           "mono8": "COLOR_GRAY2RGB"}


def is_depth_format(fmt: str, topic: str = "") -> bool:
    """Whether a CompressedImage holds depth: image_transport's "ENC; compressedDepth png|rvl" formats, a format
    that starts with a depth encoding (16UC1, 32FC1), an RVL one, or a topic named .../compressedDepth."""
    head = fmt.split(";")[0].strip()
    return ("compresseddepth" in fmt.lower() or "rvl" in fmt.lower() or head in DEPTH_ENCODINGS
            or topic.rstrip("/").endswith("compressedDepth"))


def decode_color(msg, where: str) -> np.ndarray:
    """A colour Image / CompressedImage message -> HxWx3 uint8 RGB. DataError naming `where` otherwise."""
    if hasattr(msg, "format"):  # CompressedImage
        from photoloc.data.images import decode_color as decode_bytes

        if is_depth_format(msg.format):
            raise DataError(f"{where}: a compressed depth message ({msg.format!r}) is not a colour image")
        return decode_bytes(np.asarray(msg.data, np.uint8).tobytes(), where, formats=("JPEG", "PNG"))
    if msg.encoding not in COLOR_ENCODINGS:
        raise DataError(f"{where}: colour encoding {msg.encoding!r} is not supported ({', '.join(COLOR_ENCODINGS)})")
    import cv2

    channels, _ = COLOR_ENCODINGS[msg.encoding]
    pixels = np.ascontiguousarray(_rows(msg, "u1", channels, where))
    code = _TO_RGB[msg.encoding]
    return pixels.copy() if code is None else cv2.cvtColor(pixels[..., 0] if channels == 1 else pixels,
                                                           getattr(cv2, code))


def _depth_kind(msg, where: str) -> tuple[str, float]:
    """(encoding, metres per unit) of a depth message; DataError for an encoding photoloc does not read."""
    if hasattr(msg, "format"):
        if msg.format.replace(" ", "") == COMPRESSED_DEPTH_PNG.replace(" ", ""):
            return COMPRESSED_DEPTH_PNG, 1e-3
        kind = "RVL-compressed depth, " if "rvl" in msg.format.lower() else ""
        raise DataError(f"{where}: compressed depth of format {msg.format!r} is not supported ({kind}an unsupported "
                        f"depth format; only {COMPRESSED_DEPTH_PNG!r}; or record raw 16UC1 / 32FC1 depth Images)")
    if msg.encoding not in DEPTH_ENCODINGS:
        raise DataError(f"{where}: depth encoding {msg.encoding!r} is not supported (16UC1 / mono16 millimetres, "
                        "32FC1 metres)")
    return msg.encoding, DEPTH_ENCODINGS[msg.encoding][1]


def decode_depth(msg, where: str) -> np.ndarray:
    """A depth message -> HxW as stored: uint16 units (mm) or float32 metres (NaN kept: the store zeroes it)."""
    kind, _ = _depth_kind(msg, where)
    if kind == COMPRESSED_DEPTH_PNG:
        data = np.asarray(msg.data, np.uint8).tobytes()
        png = data.find(b"\x89PNG")  # after image_transport's 12-byte ConfigHeader (format, depthQuantA, B)
        if png < 0:
            raise DataError(f"{where}: compressedDepth data holds no PNG")
        return read_depth_png(data[png:], f"{where}: compressedDepth")
    return _rows(msg, DEPTH_ENCODINGS[kind][0], 1, where)[..., 0].astype(
        np.uint16 if kind != "32FC1" else np.float32)


# --- the frames, decoded on demand ------------------------------------------------------------------------
class _Cursor:
    """Messages of one topic by index, read forward (a restart at the message's time when asked backwards);
    the last few passed messages are kept, so threads asking i+1 before i do not restart."""

    def __init__(self, reader, connections, times_ns: np.ndarray, keep: int = 8):
        self.reader, self.connections, self.times = reader, connections, times_ns
        self.gen, self.next = None, 0
        self.recent: collections.OrderedDict[int, bytes] = collections.OrderedDict()
        self.keep = keep

    def raw(self, index: int) -> bytes:
        if index in self.recent:
            return self.recent[index]
        if self.gen is None or index < self.next:
            start = int(self.times[index])
            self.gen = self.reader.messages(connections=self.connections, start=start)
            self.next = int(np.searchsorted(self.times, start, side="left"))
        for _, _, raw in self.gen:
            i, self.next = self.next, self.next + 1
            self.recent[i] = raw
            if len(self.recent) > self.keep:
                self.recent.popitem(last=False)
            if i == index:
                return raw
        self.gen = None
        raise IndexError(index)


_OPEN_LOCK = threading.Lock()


class BagFrames:
    """A Recording's frames as messages of a bag (Recording.frames): frame i is colour message `color_index[i]`
    of `color_topic` and depth message `depth_index[i]` of `depth_topic` (indices in the bag's time order).
    Thread-safe (one reader, a lock around reading; decoding outside it); picklable (the reader is reopened)."""

    def __init__(self, bag: Path, color_topic: str, depth_topic: str, color_index: np.ndarray,
                 depth_index: np.ndarray, color_times_ns: np.ndarray, depth_times_ns: np.ndarray):
        self.bag, self.color_topic, self.depth_topic = Path(bag), color_topic, depth_topic
        self.color_index, self.depth_index = np.asarray(color_index), np.asarray(depth_index)
        self.times_ns = {color_topic: np.asarray(color_times_ns), depth_topic: np.asarray(depth_times_ns)}
        self._state = None

    @property
    def topics(self) -> list[str]:
        """[colour topic, depth topic] (in the cache family: entries of other topics are kept beside)."""
        return [self.color_topic, self.depth_topic]

    @property
    def key(self) -> list:
        """What the cache key hashes for these frames: the bag, the topics, the message indices."""
        digest = hashlib.sha256(np.stack([self.color_index, self.depth_index]).astype(np.int64).tobytes())
        return [str(self.bag), self.color_topic, self.depth_topic, digest.hexdigest()]

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_state": None}

    def subset(self, keep: np.ndarray) -> "BagFrames":
        """These frames' `keep` (indices) only, as a new BagFrames of the same bag and topics."""
        keep = np.asarray(keep, dtype=np.int64)
        return BagFrames(self.bag, self.color_topic, self.depth_topic, self.color_index[keep], self.depth_index[keep],
                         self.times_ns[self.color_topic], self.times_ns[self.depth_topic])

    def _open(self):
        with _OPEN_LOCK:  # the cache's threads: one reader per process
            state = self._state
            if state is None or state[0] != os.getpid():  # not opened yet, or in another process (fork)
                reader = _open_reader(self.bag)
                weakref.finalize(self, reader.close)
                cursors = {t: _Cursor(reader, [c for c in reader.connections if c.topic == t], self.times_ns[t])
                           for t in (self.color_topic, self.depth_topic)}
                state = self._state = (os.getpid(), reader, cursors, threading.Lock())
            return state

    def _message(self, topic: str, index: int):
        _, reader, cursors, lock = self._open()
        with lock:
            try:
                raw = cursors[topic].raw(int(index))
            except IndexError:
                raise DataError(f"topic {topic}: message {index} is gone (the bag changed since it was listed)",
                                self.bag) from None
            msgtype = cursors[topic].connections[0].msgtype
        return _deserialize(reader, raw, msgtype, self.bag, topic)

    def _where(self, topic: str, index: int) -> str:
        return f"{self.bag} {topic} message {int(index)}"

    def color(self, i: int) -> np.ndarray:
        """Frame i's colour image, HxWx3 uint8 RGB."""
        j = self.color_index[i]
        return decode_color(self._message(self.color_topic, j), self._where(self.color_topic, j))

    def depth_units(self, i: int) -> np.ndarray:
        """Frame i's depth as stored: HxW uint16 mm or float32 m."""
        j = self.depth_index[i]
        return decode_depth(self._message(self.depth_topic, j), self._where(self.depth_topic, j))

    def digest(self, i: int) -> str:
        """SHA-1 of frame i's colour pixels as stored (photoloc info: repeated images)."""
        msg = self._message(self.color_topic, self.color_index[i])
        return hashlib.sha1(np.asarray(msg.data, np.uint8).tobytes()).hexdigest()


# --- listing ----------------------------------------------------------------------------------------------
def _choose(topics: dict, asked: str | None, candidates: list[str], what: str, setting: str, bag: Path) -> str:
    """The topic `asked` (DataError when the bag lacks it), else the one candidate (ConfigError for several)."""
    if asked:
        if asked not in topics:
            raise DataError(f"no {what} topic {asked!r} (data.recording.{setting}) in this bag; its topics: "
                            f"{_topics_text(topics)}", bag)
        return asked
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise DataError(f"no {what} topic found; its topics: {_topics_text(topics)}", bag)
    raise ConfigError(f"{bag}: several {what} topics {candidates}: choose one with data.recording.{setting}=TOPIC")


def _first(reader, topics: dict, topic: str, bag: Path):
    for con, _, raw in reader.messages(connections=topics[topic].connections):
        return _deserialize(reader, raw, con.msgtype, bag, topic)
    raise DataError(f"topic {topic} has no message", bag)


def _classify(reader, topics: dict, bag: Path) -> tuple[list[str], list[str]]:
    """(colour topics, depth topics) among the Image / CompressedImage topics, by their first message."""
    color, depth = [], []
    for name, info in sorted(topics.items()):
        if info.msgtype not in (IMAGE, COMPRESSED) or not info.msgcount:
            continue
        msg = _first(reader, topics, name, bag)
        if info.msgtype == COMPRESSED:
            (depth if is_depth_format(msg.format, name) else color).append(name)
        elif msg.encoding in COLOR_ENCODINGS:
            color.append(name)
        elif msg.encoding in DEPTH_ENCODINGS:
            depth.append(name)
    return color, depth


def _stream(reader, topics: dict, topic: str, bag: Path, types: tuple[str, ...]):
    """(log time ns, message) of every message of `topic`, in the bag's time order; DataError for another type."""
    if topics[topic].msgtype not in types:
        raise DataError(f"topic {topic} is {topics[topic].msgtype}, not {' or '.join(types)}", bag)
    for con, t, raw in reader.messages(connections=topics[topic].connections):
        yield t, _deserialize(reader, raw, con.msgtype, bag, topic)


def _image_list(reader, topics: dict, topic: str, bag: Path, depth: bool) -> dict:
    """Per message of an image topic: header stamps (s), log times (ns); the first message's size and kind."""
    stamps, times, first = [], [], None
    for t, msg in _stream(reader, topics, topic, bag, (IMAGE, COMPRESSED)):
        if first is None:
            first = msg
            where = f"{bag} {topic} message 0"
            kind = _depth_kind(msg, where) if depth else None
            size = (decode_depth(msg, where) if depth else decode_color(msg, where)).shape[1::-1]
        stamps.append(_stamp(msg))
        times.append(t)
    if first is None:
        raise DataError(f"topic {topic} has no message", bag)
    return {"stamps": np.asarray(stamps, np.float64), "times": np.asarray(times, np.int64), "size": tuple(size),
            "kind": kind, "frame_id": first.header.frame_id}


def _camera(reader, topics: dict, options: RecordingSettings, color_topic: str, size: tuple[int, int], bag: Path
            ) -> tuple[Intrinsics, tuple[float, ...] | None, str]:
    """(intrinsics at the colour size, distortion or None, where from): CameraInfo, or data.recording.calibration."""
    if options.calibration and options.calibration != "auto":
        from photoloc.data.tum import parse_calibration

        intr, dist, source = parse_calibration(options.calibration, bag.parent)
        if source.endswith(".json") and intr.size != size:
            raise DataError(f"the calibration is {intr.width}x{intr.height}, the images {size[0]}x{size[1]}",
                            Path(source))
        return Intrinsics(intr.fx, intr.fy, intr.cx, intr.cy, *size), dist, source
    infos = [n for n, i in topics.items() if i.msgtype == INFO]
    base = color_topic.rsplit("/", 2)[0] if color_topic.endswith(("/compressed", "/compressedDepth")) else \
        color_topic.rsplit("/", 1)[0]
    beside = [n for n in infos if n == f"{base}/camera_info"]
    topic = _choose(topics, options.info_topic, beside if len(infos) > 1 and beside else infos, "CameraInfo",
                    "info_topic", bag) if (infos or options.info_topic) else None
    if topic is None:
        raise DataError("no CameraInfo topic: give data.recording.calibration=\"fx fy cx cy [k1 k2 p1 p2 k3]\" (or "
                        f"a camera.json); its topics: {_topics_text(topics)}", bag)
    return (*_camera_info(reader, topics, topic, size, bag), topic)


#: CameraInfo distortion models read as OpenCV's k1 k2 p1 p2 k3 ("Brown Conrady": the RealSense SDK's name for it)
PLUMB_BOB_MODELS = ("plumb_bob", "rational_polynomial", "Brown Conrady")


def _camera_info(reader, topics: dict, topic: str, size: tuple[int, int], bag: Path
                 ) -> tuple[Intrinsics, tuple[float, ...] | None]:
    """(intrinsics, distortion or None) of a CameraInfo topic whose every message agrees, at the image `size`."""
    seen = set()
    for _, msg in _stream(reader, topics, topic, bag, (INFO,)):
        k = tuple(float(v) for v in getattr(msg, "k", getattr(msg, "K", ())))
        d = tuple(float(v) for v in getattr(msg, "d", getattr(msg, "D", ())))
        seen.add((int(msg.width), int(msg.height), k, d, str(msg.distortion_model)))
    if len(seen) != 1:
        raise DataError(f"topic {topic}: the CameraInfo changes during the bag ({len(seen)} different cameras); one "
                        "store holds one camera", bag)
    width, height, k, d, model = seen.pop()
    if (width, height) != tuple(size):
        raise DataError(f"topic {topic}: CameraInfo is {width}x{height}, the colour images {size[0]}x{size[1]} "
                        "(binning / ROI are not applied)", bag)
    if len(k) != 9 or k[0] <= 0 or k[4] <= 0:
        raise DataError(f"topic {topic}: no calibration in CameraInfo (K = {list(k)})", bag)
    try:
        intr = Intrinsics(k[0], k[4], k[2], k[5], width, height)
    except DataError as exc:
        raise DataError(f"topic {topic}: {exc}", bag) from None
    if not any(d):
        return intr, None
    if model in PLUMB_BOB_MODELS and len(d) >= 5 and not any(d[5:]):
        return intr, d[:5]
    raise DataError(f"topic {topic}: distortion model {model!r} with D = {list(d)} is not supported (plumb_bob / "
                    "Brown Conrady: k1 k2 p1 p2 k3; rational_polynomial only with k4-k6 = 0; fisheye or inverse "
                    "Brown Conrady images must be undistorted first)", bag)


# --- the RealSense SDK's own bags (realsense-viewer, rs-record) -----------------------------------------------
_RS_IMAGE = re.compile(r"^(/device_\d+/sensor_\d+)/(Color|Depth)_\d+/image/data$")


def _realsense_topics(topics: dict) -> tuple[list[str], list[str]]:
    """(Color_N, Depth_N) image topics of the RealSense SDK layout /device_D/sensor_S/<Stream>_N/image/data."""
    found: dict[str, list[str]] = {"Color": [], "Depth": []}
    for name in sorted(topics):
        m = _RS_IMAGE.match(name)
        if m and topics[name].msgtype == IMAGE and topics[name].msgcount:
            found[m.group(2)].append(name)
    return found["Color"], found["Depth"]


def _last(reader, topics: dict, topic: str, bag: Path):
    msg = None
    for con, _, raw in reader.messages(connections=topics[topic].connections):
        msg = _deserialize(reader, raw, con.msgtype, bag, topic)
    return msg


def _rs_extrinsics(reader, topics: dict, stream: str, bag: Path) -> tuple[str, np.ndarray]:
    """(reference group, 4x4 reference-to-stream transform) of a RealSense stream from its `<stream>/tf/<group>`
    geometry_msgs/Transform: librealsense's extrinsics from the group's reference stream (the depth sensor) to this
    stream, p_stream = R p_ref + t, R the quaternion's rotation (as librealsense's own reader, quat2rot, reads it)."""
    from scipy.spatial.transform import Rotation

    tf = sorted(t for t in topics if t.startswith(f"{stream}/tf/"))
    if len(tf) != 1:
        raise DataError(f"RealSense bag: {len(tf)} extrinsics topics {stream}/tf/N (one expected): the depth cannot "
                        "be registered to the colour camera without them", bag)
    msg = _last(reader, topics, tf[0], bag)
    q = np.array([msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w], np.float64)
    t = np.array([msg.translation.x, msg.translation.y, msg.translation.z], np.float64)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t)) and abs(np.linalg.norm(q) - 1) < 1e-3):
        raise DataError(f"topic {tf[0]}: not a rigid transform (translation {t.tolist()}, quaternion {q.tolist()})",
                        bag)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = t
    return tf[0].rsplit("/", 1)[1], T


def _rs_value(reader, topics: dict, topic: str, bag: Path):
    return _last(reader, topics, topic, bag) if topic in topics else None


def _realsense(reader, topics: dict, color_topic: str, depth_topic: str, color: dict, depth: dict, bag: Path
               ) -> dict:
    """What a RealSense SDK bag says of its two streams: the colour and depth cameras (`<stream>/info/camera_info`,
    "Brown Conrady" = OpenCV k1 k2 p1 p2 k3), depth_to_color (4x4, from the `<stream>/tf/<group>` extrinsics),
    the depth unit (m per unit, `<depth sensor>/option/Depth Units/value`, else 1 mm) and each stream's frame rate
    (`<stream>/info` StreamInfo.fps, else from the stamps)."""
    from photoloc.data.camera import Calibration

    streams = {"color": color_topic[: -len("/image/data")], "depth": depth_topic[: -len("/image/data")]}
    info = {}
    for key, stream in streams.items():
        topic = f"{stream}/info/camera_info"
        if topic not in topics:
            raise DataError(f"RealSense bag: no {topic} (the {key} stream's intrinsics); its topics: "
                            f"{_topics_text(topics)}", bag)
        size = (color if key == "color" else depth)["size"]
        info[key] = _camera_info(reader, topics, topic, size, bag)
    if info["depth"][1] is not None:
        raise DataError(f"RealSense bag: the depth stream {streams['depth']} has lens distortion {info['depth'][1]}; "
                        "photoloc registers rectified depth only", bag)
    (g_c, T_c), (g_d, T_d) = (_rs_extrinsics(reader, topics, streams[k], bag) for k in ("color", "depth"))
    if g_c != g_d:
        raise DataError(f"RealSense bag: the colour and depth extrinsics are of two reference groups ({g_c}, {g_d})",
                        bag)
    depth_to_color = T_c @ np.linalg.inv(T_d)
    calibration = Calibration(color=info["color"][0], depth=info["depth"][0], depth_to_color=depth_to_color)
    unit_msg = _rs_value(reader, topics, f"{streams['depth'].rsplit('/', 1)[0]}/option/Depth Units/value", bag)
    unit = float(unit_msg.data) if unit_msg is not None else 1e-3
    if not (np.isfinite(unit) and 0 < unit < 1):
        raise DataError(f"RealSense bag: depth unit {unit!r} m is not plausible", bag)
    fps = {}
    for key, stream in streams.items():
        msg = _rs_value(reader, topics, f"{stream}/info", bag)
        stamps = (color if key == "color" else depth)["stamps"]
        rate = float(getattr(msg, "fps", 0) or 0)
        if rate <= 0 and len(stamps) > 1:
            rate = 1.0 / float(np.median(np.diff(np.sort(stamps))))
        fps[key] = rate if rate > 0 else 30.0
    device = None
    if "/device_0/info" in topics:
        for con, _, raw in reader.messages(connections=topics["/device_0/info"].connections):
            kv = _deserialize(reader, raw, con.msgtype, bag, "/device_0/info")
            if getattr(kv, "key", "") == "Name":
                device = kv.value
    return {"calibration": calibration, "distortion": info["color"][1], "depth_unit_m": unit, "fps": fps,
            "device": device, "streams": streams}


def _pose_rows(msg, path: tuple[str, ...]) -> list[float]:
    """tx ty tz qx qy qz qw of a pose message (a Pose's position / orientation or a Transform's)."""
    obj = msg
    for name in path:
        obj = getattr(obj, name)
    p = obj.position if hasattr(obj, "position") else obj.translation
    q = obj.orientation if hasattr(obj, "orientation") else obj.rotation
    return [p.x, p.y, p.z, q.x, q.y, q.z, q.w]


def _clean(times: list[float], rows: list[list[float]]) -> tuple[np.ndarray, np.ndarray, int]:
    """Pose samples -> (increasing times, Nx4x4 poses, dropped): NaN/inf or non-unit quaternions dropped, sorted
    by time, a repeated time keeps its first sample."""
    from photoloc.data.tum import QUATERNION_NORM_TOL, poses_from_tum

    t = np.asarray(times, np.float64).reshape(-1)
    r = np.asarray(rows, np.float64).reshape(-1, 7)
    good = np.isfinite(t) & np.all(np.isfinite(r), axis=1)
    good &= np.abs(np.linalg.norm(np.where(np.isfinite(r[:, 3:]), r[:, 3:], 0), axis=1) - 1) <= QUATERNION_NORM_TOL
    t, r = t[good], r[good]
    order = np.argsort(t, kind="stable")
    t, r = t[order], r[order]
    first = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
    return t[first], poses_from_tum(r[first]), int(np.count_nonzero(~good))


def _tf_poses(reader, topics: dict, parent: str, child: str, query: np.ndarray, max_diff_s: float, bag: Path
              ) -> tuple[np.ndarray, np.ndarray, int]:
    """(ok, Mx4x4 parent_T_child at `query` times, samples dropped) from /tf and /tf_static: the tree walked from
    both frames to their common ancestor, each dynamic edge interpolated (interpolate_poses, max_diff_s)."""
    from photoloc.data.tum import interpolate_poses

    have = [t for t in ("/tf", "/tf_static") if t in topics]
    if "/tf" not in have and "/tf_static" not in have:
        raise DataError(f"no /tf topic for data.recording.tf_parent={parent!r}; its topics: {_topics_text(topics)}",
                        bag)
    samples: dict[tuple[str, str], tuple[list, list, bool]] = {}
    for topic in have:
        for _, msg in _stream(reader, topics, topic, bag, (TF,)):
            for tr in msg.transforms:
                edge = (tr.header.frame_id.strip("/"), tr.child_frame_id.strip("/"))
                entry = samples.setdefault(edge, ([], [], topic == "/tf_static"))
                entry[0].append(_stamp(tr))
                entry[1].append(_pose_rows(tr, ("transform",)))
    parent_of: dict[str, str] = {}
    for p, c in samples:
        if c in parent_of and parent_of[c] != p:
            raise DataError(f"/tf: frame {c!r} has two parents ({parent_of[c]!r}, {p!r}); not a tree", bag)
        parent_of[c] = p
    frames = sorted(set(parent_of) | set(parent_of.values()))
    parent, child = parent.strip("/"), child.strip("/")
    for name, setting in ((parent, "tf_parent"), (child, "tf_child")):
        if name not in frames:
            raise DataError(f"/tf has no frame {name!r} (data.recording.{setting}); its frames: {frames}", bag)

    def up(frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in parent_of and len(chain) <= len(frames):
            chain.append(parent_of[chain[-1]])
        return chain

    from_child, from_parent = up(child), up(parent)
    common = next((f for f in from_child if f in from_parent), None)
    if common is None:
        raise DataError(f"/tf: frames {parent!r} and {child!r} are not connected", bag)
    n, dropped = len(query), 0
    ok = np.ones(n, bool)

    def down_to(frame: str, chain: list[str]) -> np.ndarray:
        """common_T_frame at every query time."""
        nonlocal ok, dropped
        out = np.tile(np.eye(4), (n, 1, 1))
        for f in chain[: chain.index(common)]:
            times, poses, bad = _clean(*samples[(parent_of[f], f)][:2])
            dropped += bad
            if not len(times):
                ok[:] = False
                continue
            if samples[(parent_of[f], f)][2]:  # static: the latest value at all times
                edge, good = np.broadcast_to(poses[-1], (n, 4, 4)), np.ones(n, bool)
            else:
                good, edge = interpolate_poses(times, poses, query, max_diff_s)
            ok &= good
            out = np.where(good[:, None, None], edge, np.eye(4)) @ out
        return out

    world_to_common = np.linalg.inv(down_to(parent, from_parent))
    poses = world_to_common @ down_to(child, from_child)
    poses[~ok] = np.nan
    return ok, poses, dropped


def _beside(bag: Path) -> list[Path]:
    """TUM trajectory files beside a bag as TUM distributes them: `<bag>-groundtruth.txt` (or groundtruth.txt in a
    ROS 2 bag folder)."""
    stem = bag.stem if bag.is_file() else bag.name
    files = [bag.parent / f"{stem}-groundtruth.txt"] + ([bag / "groundtruth.txt"] if bag.is_dir() else [])
    return [f for f in files if f.is_file()]


def _poses(reader, topics: dict, options: RecordingSettings, query: np.ndarray, frame_id: str, bag: Path
           ) -> tuple[np.ndarray, np.ndarray, int, Path, str]:
    """(ok, Mx4x4 c2w at the colour stamps `query`, samples dropped, pose_path, source) per module docstring."""
    from photoloc.data.tum import interpolate_poses, read_trajectory

    if options.tf_parent:
        child = options.tf_child or frame_id
        if not child:
            raise DataError("the colour images have no frame_id: give data.recording.tf_child", bag)
        ok, poses, dropped = _tf_poses(reader, topics, options.tf_parent, child, query, options.gt_max_diff_s, bag)
        return ok, poses, dropped, bag, f"/tf {options.tf_parent} -> {child}"
    file, topic = None, None
    if options.pose_file:
        file = Path(options.pose_file) if Path(options.pose_file).is_absolute() else bag.parent / options.pose_file
    elif options.pose_topic:
        topic = _choose(topics, options.pose_topic, [], "pose", "pose_topic", bag)
    else:
        candidates = sorted(n for n, i in topics.items() if i.msgtype in POSE_TYPES) + [str(f) for f in _beside(bag)]
        if not candidates:  # no poses (yet): identity placeholders, the Recording's has_poses False
            return np.ones(len(query), bool), np.tile(np.eye(4), (len(query), 1, 1)), 0, bag, ""
        choice = _choose(topics, None, candidates, "pose", "pose_topic (or pose_file)", bag)
        topic, file = (choice, None) if choice in topics else (None, Path(choice))
    if topic is None:
        times, poses = read_trajectory(file)
        dropped, path, source = 0, file, str(file)
    else:
        stamps, rows = [], []
        for _, msg in _stream(reader, topics, topic, bag, tuple(POSE_TYPES)):
            stamps.append(_stamp(msg))
            rows.append(_pose_rows(msg, POSE_TYPES[topics[topic].msgtype]))
        times, poses, dropped = _clean(stamps, rows)
        if not len(times):
            raise DataError(f"topic {topic}: no valid pose ({dropped} with NaN or a non-unit quaternion)", bag)
        path, source = bag, topic
    ok, out = interpolate_poses(times, poses, query, options.gt_max_diff_s)
    return ok, out, dropped, path, source


def read_bag(bag: str | os.PathLike, options: RecordingSettings = RecordingSettings()) -> Recording:
    """One bag -> its kept frames (module docstring): colour stamps paired with depth (tum.associate), poses
    interpolated at them, intrinsics from CameraInfo; frames decoded later by the Recording's BagFrames. A bag
    without a pose source (or with data.recording.poses, applied by photoloc.data.formats) gives its frames with
    has_poses False. A RealSense SDK bag (/device_D/sensor_S/{Color,Depth}_N/...) is found by its topics: depth in
    its own camera, registered to colour by the store (Recording.calibration), see _realsense."""
    from photoloc.data.tum import associate

    bag = Path(bag).absolute()
    reader = _open_reader(bag)
    try:
        topics = reader.topics
        rs_color, rs_depth = _realsense_topics(topics)
        realsense = bool(rs_color and rs_depth)
        if realsense:  # the SDK's streams; an infrared stream (mono8) is not a colour candidate
            color_found, depth_found = rs_color, rs_depth
        else:
            color_found, depth_found = ([], []) if options.color_topic and options.depth_topic else \
                _classify(reader, topics, bag)
        color_topic = _choose(topics, options.color_topic, color_found, "colour image", "color_topic", bag)
        depth_topic = _choose(topics, options.depth_topic, depth_found, "depth image", "depth_topic", bag)
        realsense = realsense and color_topic in rs_color and depth_topic in rs_depth
        color = _image_list(reader, topics, color_topic, bag, depth=False)
        depth = _image_list(reader, topics, depth_topic, bag, depth=True)
        rs = _realsense(reader, topics, color_topic, depth_topic, color, depth, bag) if realsense else None
        if rs is not None and not (options.calibration and options.calibration != "auto"):
            intr, dist = rs["calibration"].color, rs["distortion"]
        else:
            intr, dist, _ = _camera(reader, topics, options, color_topic, color["size"], bag)
        if dist is not None and not options.undistort:
            raise ConfigError(f"{bag}: the camera has distortion {dist} and data.recording.undistort is off")
        # colour frames in stamp order, a repeated stamp once
        order = np.argsort(color["stamps"], kind="stable")
        unique = np.concatenate([[True], np.diff(color["stamps"][order]) > 0])
        ci = order[unique]
        skipped = {"colour messages with a repeated stamp": int(np.count_nonzero(~unique))}
        # a RealSense bag's streams run at their own rates: a colour frame takes the depth frame nearest in time
        # within one frame period of the slower stream (unless data.recording.max_diff_s says otherwise)
        max_diff = options.association_s(1.0 / min(rs["fps"].values()) if rs is not None else 0.02)
        pairs = associate(color["stamps"][ci], depth["stamps"], options.offset_s, max_diff)
        skipped[f"without depth within {max_diff:g} s"] = len(ci) - len(pairs)
        if not pairs:
            raise DataError(f"no colour message of {color_topic} has a depth message of {depth_topic} within "
                            f"{max_diff:g} s (data.recording.max_diff_s / offset_s)", bag)
        ci, di = ci[[i for i, _ in pairs]], np.array([j for _, j in pairs], np.int64)
        stamps = color["stamps"][ci]
        if options.poses:  # the poses come from that file (photoloc.data.formats.apply_pose_file)
            ok, poses, dropped, pose_path, source = np.ones(len(ci), bool), np.tile(np.eye(4), (len(ci), 1, 1)), \
                0, bag, ""
        else:
            ok, poses, dropped, pose_path, source = _poses(reader, topics, options, stamps, color["frame_id"], bag)
    finally:
        reader.close()
    has_poses = bool(source)
    if has_poses:
        skipped[f"without ground truth within {options.gt_max_diff_s:g} s"] = int(np.count_nonzero(~ok))
    if dropped:
        skipped["pose samples dropped (NaN or not a unit quaternion)"] = dropped
    if not np.any(ok):
        raise DataError(f"no pose from {source} within {options.gt_max_diff_s:g} s of any of the {len(stamps)} "
                        f"colour frames of {color_topic} (images {stamps.min():.3f}-{stamps.max():.3f} s)", bag)
    gaps = np.abs(stamps - depth["stamps"][di] - options.offset_s)
    ci, di, stamps, poses = ci[ok], di[ok], stamps[ok], poses[ok]
    unit = rs["depth_unit_m"] if rs is not None else depth["kind"][1]
    scale = 1.0 / options.depth_factor if options.depth_factor else unit
    frames = BagFrames(bag, color_topic, depth_topic, ci, di, color["times"], depth["times"])
    n = len(ci)
    extra = {"depth_time_gap_s": {"median": float(np.median(gaps)), "max": float(np.max(gaps))}}
    calibration = None
    if rs is not None:
        calibration = rs["calibration"]
        if (calibration.color.fx, calibration.color.fy, calibration.color.cx, calibration.color.cy) != (
                intr.fx, intr.fy, intr.cx, intr.cy):  # data.recording.calibration given for the colour camera
            from photoloc.data.camera import Calibration

            calibration = Calibration(color=intr, depth=calibration.depth, depth_to_color=calibration.depth_to_color)
        extra["realsense"] = {"device": rs["device"], "fps": rs["fps"], "depth_unit_m": rs["depth_unit_m"],
                              "depth_intrinsics": calibration.depth.to_dict(),
                              "depth_to_color": calibration.depth_to_color.tolist(), "streams": rs["streams"]}
    return Recording(name=bag.stem if bag.is_file() else bag.name, folder=bag, color_paths=[bag] * n,
                     depth_paths=[bag] * n, timestamps=stamps, poses=poses, intrinsics=intr, depth_scale=scale,
                     pose_path=pose_path, distortion=dist, skipped=skipped,
                     sources=_sources(bag) + ([pose_path] if pose_path != bag else []),
                     names=[f"{color_topic}#{int(i)}" for i in ci], format="rosbag", frames=frames,
                     has_poses=has_poses, calibration=calibration, extra=extra)


def recordings(root: str | os.PathLike, options: RecordingSettings | None = None) -> list[Recording]:
    """Every bag under ROOT (find_bags), read with `options` (photoloc.data.formats)."""
    options = options or RecordingSettings()
    options.validate()
    return [read_bag(b, options) for b in find_bags(root)]
