"""The benchmarks' harness: what every script records (the machine, the git commit, the command), where the data
is (the real samples), how a frame store is opened and a synthetic room made, and the JSON + Markdown result files
with one footer. Benchmarks import this module (and the library), never each other."""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np

from photoloc import cpu

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"


# --- the machine, the commit, the command --------------------------------------------------------------------
def load_average() -> list[float] | None:
    return [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None


#: environment variables that cap the kernels a run uses below what the CPU has (recorded when set)
ISA_CAPS = (cpu.ONEDNN_ENV, "OPENCV_CPU_DISABLE", cpu.ENV)


def caps_text(caps: dict[str, str]) -> str:
    """machine()["isa_caps"] as `NAME=value, ...`."""
    return ", ".join(f"{k}={v}" for k, v in caps.items())


def machine() -> dict:
    """CPU model (from /proc/cpuinfo) and its int8 / bf16 features (photoloc.cpu: "isa", "vnni", "native_bf16",
    "cpu_features_source"), cores, load average, library versions (and the GPU when CUDA is up)."""
    import torch

    from photoloc.cpu import cpu_features

    features = cpu_features().describe()
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    info = {"cpu": features["cpu"], "cores": os.cpu_count(), "usable_cores": usable,
            "torch_threads": torch.get_num_threads(), "isa": features["isa"], "vnni": features["vnni"],
            "native_bf16": features["native_bf16"], "cpu_features_source": features["source"],
            "load_average_at_start": load_average(),
            "python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "platform": platform.platform()}
    caps = {k: os.environ[k] for k in ISA_CAPS if os.environ.get(k)}
    if caps:  # a run with the kernels capped (e.g. an AVX2-only CPU rehearsed on an AVX-512 one) says so
        info["isa_caps"] = caps
    for name in ("torchvision", "kornia", "onnxruntime"):
        try:
            info[name] = __import__(name).__version__
        except ImportError:
            pass
    if torch.cuda.is_available():
        info.update(gpu=torch.cuda.get_device_name(0), cuda=torch.version.cuda, cudnn=torch.backends.cudnn.version(),
                    cudnn_allow_tf32=torch.backends.cudnn.allow_tf32, cudnn_benchmark=torch.backends.cudnn.benchmark,
                    matmul_allow_tf32=torch.backends.cuda.matmul.allow_tf32)
    return info


def git_commit() -> str | None:
    """The repository's HEAD commit (with '+dirty' when tracked files differ), or None without git."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (head + ("+dirty" if dirty else "")) or None


def command_line(module: str, argv: list[str] | None = None) -> str:
    """The command that reruns this benchmark: `<python> -m <module> <args>` (argv None: this process's)."""
    args = sys.argv[1:] if argv is None else list(argv)
    return " ".join(shlex.quote(a) for a in [sys.executable, "-m", module, *args])


def record(module: str, argv: list[str] | None = None) -> dict:
    """The start of every result: {"machine", "command", "commit"} (command_line(module, argv), git_commit())."""
    return {"machine": machine(), "command": command_line(module, argv), "commit": git_commit()}


def comma_ints(text: str) -> list[int]:
    """argparse type: "1,2,4" -> [1, 2, 4]."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


# --- the result files ----------------------------------------------------------------------------------------
def _loads(values) -> str:
    return ", ".join(f"{v:.2f}" for v in values) if values else "n/a"


def footer(result: dict) -> str:
    """The one Markdown footer: the machine (CPU model, cores, ISA, int8 VNNI / native bf16, torch and its threads,
    the load average at start and end) and the command with its commit, from result["machine"] / ["command"]."""
    m = result.get("machine") or {}
    commit = result.get("commit") or result.get("git") or result.get("git_commit")
    libs = f"torch {m.get('torch')} ({m.get('torch_threads')} thread(s))" + (
        f", onnxruntime {m['onnxruntime']}" if m.get("onnxruntime") else "")
    gpu = f", GPU {m['gpu']} (CUDA {m.get('cuda')})" if m.get("gpu") else ""
    if m.get("isa_caps"):
        libs += "; kernels capped: " + caps_text(m["isa_caps"])
    lines = ["", "---", "",
             f"Machine: {m.get('cpu')}, {m.get('cores')} cores ({m.get('usable_cores')} usable; "
             f"{', '.join(m.get('isa') or []) or 'isa n/a'}; int8 VNNI {'yes' if m.get('vnni') else 'no'}, native "
             f"bf16 {'yes' if m.get('native_bf16') else 'no'}), {libs}{gpu}; load average (1, 5, 15 min) at start "
             f"{_loads(m.get('load_average_at_start'))}, at end {_loads(m.get('load_average_at_end'))} "
             "(a machine shared with other sessions: wall times vary with the load).", "",
             f"Command: `{result.get('command')}`" + (f" (commit {commit})" if commit else "")]
    return "\n".join(lines)


def write_results(out: Path | None, stem: str, result: dict, markdown: str) -> None:
    """out/<stem>.json and out/<stem>.md (`markdown` + footer(result); out None: benchmarks/results), and the table
    on stdout. Records the load average at the end in result["machine"] (unless the script did)."""
    out = Path(out) if out else RESULTS
    out.mkdir(parents=True, exist_ok=True)
    if isinstance(result.get("machine"), dict):
        result["machine"].setdefault("load_average_at_end", load_average())
    markdown = markdown.rstrip("\n") + "\n" + footer(result) + "\n"
    from photoloc.data.files import write_files_atomic

    write_files_atomic({out / f"{stem}.json": (json.dumps(result, indent=2, default=str) + "\n").encode(),
                        out / f"{stem}.md": markdown.encode()}, "benchmark results")
    print(markdown)
    print(f"wrote {out / (stem + '.json')} and {out / (stem + '.md')}")


def run(main) -> None:
    """sys.exit(main()), with photoloc's deliberate errors as one line and exit code 2."""
    from photoloc.errors import PhotolocError

    try:
        sys.exit(main())
    except PhotolocError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


def stats(values) -> dict:
    """median, p25, p75, mean, max of a list of numbers (float64)."""
    v = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(v)), "p25": float(np.percentile(v, 25)), "p75": float(np.percentile(v, 75)),
            "mean": float(v.mean()), "max": float(v.max())}


# --- data: the real samples, frame stores, synthetic rooms -----------------------------------------------------
def default_root() -> Path:
    """The real 7-Scenes sample: $PHOTOLOC_7SCENES_SAMPLE, else ../shared/data/7scenes-sample next to the repo."""
    env = os.environ.get("PHOTOLOC_7SCENES_SAMPLE")
    return Path(env) if env else REPO.parent / "shared" / "data" / "7scenes-sample"


def default_tum() -> Path:
    """The real TUM fr1/rpy sample: $PHOTOLOC_TUM_SAMPLE, else ../shared/data/tum-fr1-rpy-sample."""
    env = os.environ.get("PHOTOLOC_TUM_SAMPLE")
    return Path(env) if env else REPO.parent / "shared" / "data" / "tum-fr1-rpy-sample"


def open_store(root: Path, scene: str, split: str, width: int, height: int, **options):
    """FrameStore.open(root, scene, split, FrameSettings(width, height, register_depth=, max_depth_m=), ...):
    `options` are FrameSettings' fields and FrameStore.open's (cache_dir, use_cache, workers, progress: off)."""
    import dataclasses

    from photoloc.data.cache import FrameStore
    from photoloc.data.frames import FrameSettings

    fields = {f.name for f in dataclasses.fields(FrameSettings)}
    settings = FrameSettings(width, height, **{k: v for k, v in options.items() if k in fields})
    rest = {"progress": False, **{k: v for k, v in options.items() if k not in fields}}
    return FrameStore.open(root, scene, split, settings, **rest)


def synth_room(root: Path, scene: str = "room", seed: int = 0, **config) -> Path:
    """ROOT/scene rendered by photoloc.data.synth.write_scene(SynthConfig(**config), seed) unless it is there
    (its TrainSplit.txt): the same files as `photoloc synth ROOT --scene NAME --seed SEED` with those settings
    (no config = the CLI's defaults: 640x480, 4 sequences x 200 frames, exact depth). Returns root."""
    from photoloc.data.synth import SynthConfig, write_scene

    if not (Path(root) / scene / "TrainSplit.txt").is_file():
        write_scene(root, scene, SynthConfig(**config), seed=seed)
    return Path(root)


def evenly(store, n: int) -> list[np.ndarray]:
    """n images of the store, evenly spaced."""
    idx = np.linspace(0, len(store) - 1, num=min(n, len(store))).round().astype(int)
    return [store.image(int(i)) for i in idx]


def to_tensor(images: list[np.ndarray]):
    """HxWx3 uint8 images -> Nx3xHxW float tensor in [0, 1]."""
    import torch

    return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div_(255.0).contiguous()


def timing_model(backbone: str, calibration):
    """A PoseRegressor to time. EfficientNet-Lite0: the ImageNet trunk. Others: random weights whose BatchNorm
    statistics are taken from `calibration` (Nx3xHxW real frames), so that activations have a trained net's scale
    rather than a random net's, which can be tiny (denormal floats are slow on x86)."""
    import torch

    from photoloc.models import PoseRegressor

    torch.manual_seed(0)
    if backbone == "efficientnet_lite0":
        return PoseRegressor(backbone, pretrained="imagenet").eval()
    model = PoseRegressor(backbone)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.reset_running_stats()
            m.momentum = None
    model.train()
    with torch.no_grad():
        for i in range(0, len(calibration), 8):
            model(calibration[i:i + 8])
    return model.eval()


# --- training runs (photoloc.train's log files) ----------------------------------------------------------------
def read_log(run_dir: Path, name: str) -> list[dict[str, str]]:
    """The rows of a training run's log.csv or val.csv (written by photoloc.train); [] when the run has none."""
    path = Path(run_dir) / name
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def logged_images_per_s(run_dir: Path) -> float | None:
    """Median images/s of a training run's log.csv intervals, the first (its warm-up) left out; None without rows."""
    import statistics

    logged = [float(row["images_per_s"]) for row in read_log(run_dir, "log.csv")]
    return statistics.median(logged[1:] or logged) if logged else None


# --- the map localizer's benchmarks (bench_maploc, bench_tracker, bench_confidence) ----------------------------
SYNTH = {  # the demo's room (photoloc.demo.DEMO_SYNTH), and one with Kinect-like depth and a lighting change
    "demo": dict(width=640, height=480, sequences=6, frames=150, test_sequences=(5, 6)),
    "kinect": dict(width=640, height=480, sequences=4, frames=150, test_sequences=(4,), kinect_depth=True,
                   lighting_change=True),
    "kinect_rs": dict(width=640, height=480, sequences=4, frames=150, test_sequences=(4,), kinect_depth=True,
                      lighting_change=True, readout_s=0.02),  # the same room seen by a rolling shutter (TUM's ~21 ms)
}


def summary(pred) -> dict:
    """photoloc.evaluate.pose_metrics of Predictions, overall and per sequence."""
    from photoloc.evaluate import pose_metrics

    t, r = pred.errors()
    seqs = np.array(pred.sequences)
    out = pose_metrics(t, r)
    out["per_sequence"] = {s: pose_metrics(t[seqs == s], r[seqs == s]) for s in sorted(set(pred.sequences))}
    return out


def stores(args):
    """(map store, query store, what) at the scene's own resolution: map = training split, queries = every
    args.every-th test frame; with args.tune map = training split minus its last sequence (or args.held, when
    given), queries = that one."""
    from photoloc.data.cache import FrameStore
    from photoloc.data.camera import load_calibration
    from photoloc.data.frames import FrameSettings
    from photoloc.data.sevenscenes import list_frames

    calibration = load_calibration(args.root / args.scene)
    settings = FrameSettings(*calibration.color.size)
    train = list_frames(args.root, args.scene, "train")
    held = getattr(args, "held", None)
    if args.tune:  # held-out training sequence as queries
        last = held or train[-1].sequence
        map_records = [r for r in train if r.sequence != last]
        query_records = [r for r in train if r.sequence == last]
        what = f"tune: map = training split without {last}, queries = {last}"
    else:
        map_records, query_records = train, list_frames(args.root, args.scene, "test")
        what = "map = training split, queries = test split"
    query_records = query_records[::args.every]
    mk = lambda recs, name: FrameStore.from_records(recs, calibration, settings, progress=False, split=name)  # noqa: E731
    tag = f"-{last}" if args.tune and held else ""
    return (mk(map_records, f"train-map{tag}" if args.tune else "train"),
            mk(query_records, f"tune-queries{tag}-{args.every}" if args.tune else f"test-every{args.every}"), what)


def use_synth(args) -> None:
    """With args.synth: render that room of SYNTH into args.synth_dir once and point args.root / args.scene at
    it; else the real sample by default."""
    if args.synth:
        args.scene = f"room-{args.synth}"
        args.root = synth_room(args.synth_dir, args.scene, **SYNTH[args.synth])
    args.root = args.root or default_root()


def reusable_map(path: Path, store, descriptor_size: tuple[int, int] | None = None, features=None,
                 jpeg_quality: int | None = None, max_overlap: float = 1.0, jpeg_chroma: str | None = None):
    """The map at `path` if it was built (with today's defaults, or these features) from exactly these frames
    (those select_keyframes keeps at max_overlap), else None."""
    from photoloc.maploc import Map
    from photoloc.maploc.features import FeatureConfig
    from photoloc.maploc.map import select_keyframes

    try:
        the_map = Map.open(path)
    except Exception:
        return None
    poses = store.poses()[select_keyframes(store, 1, max_overlap)] if max_overlap < 1 else store.poses()
    same = (len(the_map) == len(poses) and np.array_equal(the_map.poses(), poses)
            and the_map.manifest["settings"].get("max_overlap", 1.0) == max_overlap
            and the_map.points_mid_row == bool(the_map.readout_s)
            and the_map.manifest["settings"]["features"] == vars(features or FeatureConfig())
            and (descriptor_size is None or the_map.manifest["descriptor"]["size"] == list(descriptor_size))
            and (jpeg_quality is None or the_map.manifest["encoding"]["jpeg_quality"] == jpeg_quality)
            and (jpeg_chroma is None or the_map.manifest["encoding"].get("jpeg_chroma", "420") == jpeg_chroma))
    return the_map if same else None


# --- recordings for the mapping benchmarks (bench_mapping, bench_edge_geometry): each a dict {"name",
# "frames": [(rgb HxWx3 uint8, depth HxW m, K 3x3)], "gt": Nx4x4 camera-to-world, "times": N s} ------------------
def mapping_synthetic(n: int, size: tuple[int, int], seed: int = 1, depth_lag: float = 0.0,
                      readout_s: float = 0.0) -> dict:
    """A synthetic room: n frames of a loop, Kinect-like depth, the second half under another lighting.
    depth_lag: each depth image is rendered this many frames later than its colour image (the pose interpolated),
    as an unsynchronised RGB-D camera pairs them; the ground truth stays the colour camera's. readout_s: the colour
    camera's rolling shutter (SyntheticScene.render_rolling at 30 frames/s; the ground truth: the middle row's)."""
    from photoloc.data.synth import SynthConfig, SyntheticScene
    from photoloc.data.synth.motion import loop_poses
    from photoloc.poses import interpolate_poses

    scene = SyntheticScene(SynthConfig(width=size[0], height=size[1], kinect_depth=True, lighting_change=True,
                                       readout_s=readout_s), seed=seed)
    poses = loop_poses(scene.trajectories()[0][0], n, radius=0.4, yaw_deg=30.0)
    t = np.arange(n, dtype=np.float64)
    _, lagged = interpolate_poses(t, poses, np.clip(t + depth_lag, 0, n - 1))
    rng = np.random.default_rng(seed)
    frames = []
    for i, pose in enumerate(poses):
        light = None if i < n // 2 else 1
        hits, rgb = scene._trace(pose, light, colour=not readout_s)  # a rolling shutter: its own colour below
        if readout_s:
            rgb = scene.render_rolling(poses, i, light)
        if depth_lag:
            hits, _ = scene._trace(lagged[i], light)
        depth = scene.config.kinect.apply(hits.depth, scene.layout.scene.incidence_cos(hits), rng)
        frames.append((rgb, depth.astype(np.float32), scene.K.copy()))
    lag = (f", depth {depth_lag:g} frames late" if depth_lag else "") + (
        f", a {1000 * readout_s:g} ms rolling shutter" if readout_s else "")
    which = f", seed {seed}" if seed != 1 else ""
    return {"name": f"synthetic room ({n} frames, loop, lighting change{lag}{which})", "frames": frames, "gt": poses,
            "times": np.arange(n) / 30.0}


def mapping_kinect_room(synth_dir: Path) -> dict:
    """benchmarks.bench_maploc's synthetic Kinect room (Kinect-like depth, a lighting change; rendered into
    synth_dir when absent): its training split's three sequences as one stream, returns and look-alike places
    (a loop 0.85 m off passed the front end's drift bound there)."""
    args = argparse.Namespace(root=None, scene="redkitchen", synth="kinect", synth_dir=synth_dir, tune=False, every=1)
    use_synth(args)
    store, _, _ = stores(args)
    frames = [(f.image, f.depth, f.K) for f in (store.frame(i) for i in range(len(store)))]
    return {"name": f"synthetic Kinect room, its training split as one stream ({len(frames)} frames, 3 sequences)",
            "frames": frames, "gt": store.poses(), "times": np.arange(len(frames)) / 30.0}


def mapping_tum(root: Path, cache: Path, calibration: str = "ros") -> dict:
    """The TUM sample read with `calibration` ("ros": the benchmark's recommended 525 px pinhole, as recorded; a
    distorted one such as "fr1": undistorted on read; "fx fy cx cy": that pinhole, as recorded)."""
    from photoloc.data.frames import FrameSettings
    from photoloc.data.recording import RecordingSettings
    from photoloc.data.tum import open_tum

    pinhole = calibration == "ros" or calibration[:1].isdigit()  # "fx fy cx cy": as given, no distortion
    options = RecordingSettings(calibration=calibration, undistort=not pinhole)
    store = open_tum(root, "all", FrameSettings(640, 480), options, cache_dir=cache / calibration.replace(" ", "_"),
                     progress=False)
    frames = [(f.image, f.depth, f.K) for f in (store.frame(i) for i in range(len(store)))]
    how = ("the ROS default 525 px, as recorded" if calibration == "ros" else
           f"fx fy cx cy {calibration}, as recorded" if pinhole else f"{calibration}, undistorted")
    return {"name": f"TUM fr1/rpy sample ({len(frames)} frames), calibration {how}", "frames": frames,
            "gt": store.poses(), "times": np.array([r.timestamp for r in store.records])}


def mapping_sevenscenes(root: Path, cache: Path) -> list[dict]:
    from photoloc.data.cache import FrameStore
    from photoloc.data.camera import load_calibration
    from photoloc.data.frames import FrameSettings
    from photoloc.data.sevenscenes import list_frames

    out = []
    records = list_frames(root, "redkitchen", "all")
    calibration = load_calibration(root / "redkitchen")
    for seq in sorted({r.sequence for r in records}):
        recs = [r for r in records if r.sequence == seq]
        store = FrameStore.from_records(recs, calibration, FrameSettings(640, 480, register_depth=True),
                                        cache_dir=cache, progress=False, split=seq)
        frames = [(f.image, f.depth, f.K) for f in (store.frame(i) for i in range(len(store)))]
        out.append({"name": f"7-Scenes RedKitchen {seq} ({len(frames)} frames)", "frames": frames,
                    "gt": store.poses(), "times": np.arange(len(frames)) / 30.0, "sequence": seq})
    return out
