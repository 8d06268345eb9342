"""`photoloc <command>`: the command-line interface. Each command parses its arguments here and calls the
stage module that does the work; errors photoloc raises on purpose are printed as one line (exit 2); a
training stopped by SIGINT/SIGTERM exits 130/143 after writing its checkpoint; Ctrl-C in any other command
exits 130 with one line (every writer removes its partial files on the way out)."""

from __future__ import annotations

import argparse
import sys

from photoloc.errors import Interrupted, PhotolocError


# --- synth -------------------------------------------------------------------------------------------
def _add_synth(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="render a synthetic RGB-D scene in 7-Scenes layout",
                       description="Render a synthetic RGB-D scene (exact poses and depth) and write it as "
                                   "ROOT/NAME in the 7-Scenes layout plus camera.json (depth registered).")
    p.add_argument("root", help="dataset root; the scene is written to ROOT/NAME")
    p.add_argument("--scene", required=True, help="scene name (folder under ROOT)")
    p.add_argument("--seed", type=int, default=0, help="random seed: same seed, same files (default 0)")
    p.add_argument("--width", type=int, default=640, help="image width in pixels (default 640)")
    p.add_argument("--height", type=int, default=480, help="image height in pixels (default 480)")
    p.add_argument("--sequences", type=int, default=4, help="number of sequences (default 4)")
    p.add_argument("--frames", type=int, default=200, help="frames per sequence (default 200)")
    p.add_argument("--test-sequences", default="",
                   help="comma-separated 1-based sequences for TestSplit.txt (default: the last quarter, >= 1)")
    p.add_argument("--step", type=float, default=0.01, dest="step_m",
                   help="mean hand-held translation per frame in metres (default 0.01)")
    p.add_argument("--kinect-depth", action="store_true",
                   help="Kinect-like depth: noise growing with z^2, holes at edges, 0.4-4 m range, dropouts")
    p.add_argument("--lighting-change", action="store_true", help="a different lighting per sequence")
    p.add_argument("--outdoor", action="store_true",
                   help="street loop driven by a car, sparse LIDAR depth (< 5 %% of pixels, < 20 m)")
    p.add_argument("--layout", choices=["7scenes", "robotcar"], default="7scenes",
                   help="robotcar (with --outdoor): write --sequences traversals ROOT/NAME-01, ... in the Oxford "
                        "RobotCar layout (raw Bayer images, INS, VO, LIDAR scans, models/, extrinsics/)")
    p.add_argument("--no-mipmap", action="store_true",
                   help="plain bilinear textures (exactly view-independent colour, aliases at low resolution)")
    p.add_argument("--png-level", type=int, default=1, help="deflate level of the PNG files, 0-3 (default 1)")
    p.add_argument("--readout", type=float, default=0.0, dest="readout_s",
                   help="a rolling-shutter colour camera: rows read out top to bottom over this many seconds at 30 "
                        "frames/s (a Kinect's: ~0.02; default 0, a global shutter)")
    p.add_argument("--overwrite", action="store_true", help="replace ROOT/NAME if photoloc synth made it")
    p.set_defaults(func=_run_synth)


def _run_synth(args: argparse.Namespace) -> int:
    import time

    from photoloc.data.synth import SynthConfig, read_synth_info, write_scene
    from photoloc.errors import ConfigError

    if args.layout == "robotcar":
        return _run_synth_robotcar(args)
    try:
        test = tuple(int(x) for x in args.test_sequences.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"--test-sequences must be comma-separated integers, got {args.test_sequences!r}") from None
    config = SynthConfig(width=args.width, height=args.height, sequences=args.sequences, frames=args.frames,
                         test_sequences=test, step_m=args.step_m, kinect_depth=args.kinect_depth,
                         lighting_change=args.lighting_change, outdoor=args.outdoor,
                         mipmap=not args.no_mipmap, png_compress_level=args.png_level, readout_s=args.readout_s)

    def progress(done: int, total: int) -> None:  # a live counter on a terminal only
        if done == total or done % 20 == 0:
            print(f"\r  rendering {done}/{total} frames", end="\n" if done == total else "", file=sys.stderr,
                  flush=True)

    start = time.perf_counter()
    path = write_scene(args.root, args.scene, config, args.seed, overwrite=args.overwrite,
                       progress=progress if sys.stderr.isatty() else None)
    seconds = time.perf_counter() - start
    info = read_synth_info(path)
    total = sum(s["frames"] for s in info["sequences"])
    k = info["intrinsics"]
    kind = "outdoor street loop, LIDAR depth" if config.outdoor else (
        "indoor room, " + ("Kinect-like depth" if config.kinect_depth else "exact depth"))
    print(f"photoloc synth: wrote {path.resolve()}")
    print(f"  {kind}; lighting change: {'yes' if config.lighting_change else 'no'}; seed {args.seed}")
    print(f"  resolution {config.width}x{config.height}, fx=fy={k['fx']:.1f}, cx={k['cx']:.1f}, cy={k['cy']:.1f}")
    for split in ("train", "test"):
        seqs = [s for s in info["sequences"] if s["split"] == split]
        listed = ", ".join(f"{s['sequence']} ({s['frames']} frames)" for s in seqs)
        print(f"  {split:5s}: {listed}; {sum(s['frames'] for s in seqs)} frames")
    coverage = sum(s["depth_coverage"] * s["frames"] for s in info["sequences"]) / total
    print(f"  depth coverage: {100 * coverage:.2f} % of pixels (mean over frames)")
    print(f"  {total} frames in {seconds:.1f} s = {total / seconds:.1f} frames/s (render + write)")
    return 0


def _run_synth_robotcar(args: argparse.Namespace) -> int:
    import time

    from photoloc.data.synth.robotcar import RobotCarSynthConfig, write_robotcar
    from photoloc.errors import ConfigError

    if not args.outdoor:
        raise ConfigError("--layout robotcar renders the outdoor street: add --outdoor")
    config = RobotCarSynthConfig(width=args.width, height=args.height, frames=args.frames)
    start = time.perf_counter()
    names = [f"{args.scene}-{k + 1:02d}" for k in range(args.sequences)]
    for k, name in enumerate(names):  # one street (the seed), each traversal from its own start on the loop
        path = write_robotcar(args.root, name, config, seed=args.seed, start=None if k == 0 else 37.0 * k,
                              overwrite=args.overwrite)
        print(f"photoloc synth: wrote {path.resolve()} ({args.frames} images {args.width}x{args.height})")
    print(f"  models/ and extrinsics/ in {args.root}; {time.perf_counter() - start:.1f} s")
    if len(names) > 1:
        print(f"  train: photoloc train --data {args.root} --dataset robotcar data.train_split={','.join(names[:-1])} "
              f"data.val_split={names[-1]} --out RUN")
    return 0


# --- train -------------------------------------------------------------------------------------------
def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a pose regressor (the paper's recipe or the cpu preset)",
                       description="Train on ROOT/NAME (7-Scenes layout). Settings: preset <- --config YAML <- "
                                   "key=value overrides, e.g. loss.lambda_p=0 model.backbone=resnet18. "
                                   "The resolved config is saved as RUN/config.yaml.")
    p.add_argument("--data", help="dataset root (ROOT/NAME/...)")
    p.add_argument("--scene", help="scene name")
    p.add_argument("--dataset", choices=_datasets(),
                   help="data.dataset: robotcar reads RobotCar traversals, named by data.train_split=A[,B] "
                        "data.val_split=C (docs/robotcar.md); tum / scannet / nerfstudio / rosbag read a recording as "
                        "it is (--data FOLDER or bag, data.recording.* settings, docs/data.md)")
    p.add_argument("--preset", default="cpu", help="paper | cpu (default: cpu)")
    p.add_argument("--config", help="YAML file of settings (same keys as RUN/config.yaml)")
    p.add_argument("--out", help="run folder to create")
    p.add_argument("--resume", metavar="RUN", help="continue the killed or interrupted run in RUN exactly")
    p.add_argument("--overwrite", action="store_true", help="replace the run already in --out (its files are deleted)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("overrides", nargs="*", metavar="key=value")
    p.set_defaults(func=_run_train)


def _run_train(args: argparse.Namespace) -> int:
    from omegaconf import OmegaConf

    from photoloc import train as training

    if args.resume:
        if args.data or args.scene or args.out or args.config or args.overwrite:
            raise PhotolocError("--resume RUN takes no --data/--scene/--out/--config/--overwrite: the run's "
                                "config.yaml is used")
        metrics = training.resume_run(args.resume, list(args.overrides))
        run = args.resume
    else:
        overrides = list(args.overrides)
        if args.data:
            overrides.append(f"data.root={args.data}")
        if args.scene:
            overrides.append(f"data.scene={args.scene}")
        if args.dataset:
            overrides.append(f"data.dataset={args.dataset}")
        cfg = training.resolve_config(args.preset, args.config, overrides)
        if args.print_config:
            print(OmegaConf.to_yaml(OmegaConf.structured(cfg)))
            return 0
        if not args.out:
            raise PhotolocError("--out RUN is required (the run folder to create)")
        metrics = training.train(cfg, args.out, overwrite=args.overwrite)
        run = args.out
    if metrics and "recall" in metrics:
        print(training.format_table(metrics))
        print(f"run: {run}  (metrics, predictions and plots in {run}/eval)")
    return 0


# --- eval --------------------------------------------------------------------------------------------
def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate a trained model on a split: metrics.json, CSV, plots")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--run", help="run folder (uses RUN/checkpoints/final.pt, else last.pt)")
    g.add_argument("--checkpoint", help="checkpoint file")
    g.add_argument("--trajectory", metavar="EST", help="score this TUM trajectory file against --reference: evo's "
                   "APE (SE(3)-aligned, no scale) and RPE, OUT/metrics.json + OUT/trajectory.png (default OUT: "
                   "EST-eval next to it)")
    p.add_argument("--reference", metavar="GT", help="with --trajectory: the reference TUM trajectory file")
    p.add_argument("--max-diff", type=float, default=0.02,
                   help="with --trajectory: pair poses at most this many seconds apart (default 0.02)")
    p.add_argument("--no-align", action="store_true",
                   help="with --trajectory: score the estimate in the reference's frame as is (a relocalizer)")
    p.add_argument("--rpe-delta", type=float, default=1.0, help="with --trajectory: RPE step (default 1)")
    p.add_argument("--rpe-unit", choices=("frames", "m"), default="frames",
                   help="with --trajectory: the RPE step's unit (default frames)")
    p.add_argument("--map", help="evaluate the map localizer against this map (with --run/--checkpoint: its prior)")
    p.add_argument("--data", help="dataset root (default: the run's)")
    p.add_argument("--scene", help="scene name (default: the run's)")
    p.add_argument("--split", default="test", help="train | test | all (default: test)")
    p.add_argument("--out", help="output folder (default: RUN/eval-SPLIT, next to the checkpoint, or with --map "
                                 "MAP-eval-SPLIT next to the map)")
    p.add_argument("--engine", default="eager", help="inference engine (see `photoloc localize --help`)")
    p.add_argument("--track", action="store_true",
                   help="with --map: track each sequence in order (photoloc.maploc.tracker) instead of per frame")
    _add_dataset_options(p)
    _add_localizer_options(p)
    _add_tracker_options(p)
    p.set_defaults(func=_run_eval)


def _run_eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    if args.trajectory or args.reference:
        return _run_trajectory_eval(args)
    from photoloc.evaluate import evaluate_checkpoint, format_table

    if args.run:
        run = Path(args.run)
        ckpt = run / "checkpoints" / "final.pt"
        if not ckpt.is_file():
            ckpt = run / "checkpoints" / "last.pt"
        out = Path(args.out) if args.out else run / f"eval-{args.split}"
    elif args.checkpoint:
        ckpt = Path(args.checkpoint)
        out = Path(args.out) if args.out else ckpt.parent / f"eval-{args.split}"
    else:
        ckpt = None
    if args.map:
        args.checkpoint = str(ckpt) if ckpt else None
        return _run_map_eval(args)
    if ckpt is None:
        from photoloc.errors import ConfigError

        raise ConfigError("eval: give --run or --checkpoint (the regressor), or --map (the map localizer)")
    metrics = evaluate_checkpoint(ckpt, out, root=args.data, scene=args.scene, split=args.split,
                                  engine=args.engine)
    print(format_table(metrics))
    _print_trajectory_metrics(metrics, out)
    print(f"wrote {out}/metrics.json, predictions.csv and plots: " + ", ".join(metrics["plots"]))
    if metrics.get("nonfinite_predictions"):
        print(f"photoloc eval: error: {ckpt}: the model gave NaN/inf poses for {metrics['nonfinite_predictions']} "
              f"of {metrics['frames']} frames (a diverged training?)", file=sys.stderr)
        return 2
    return 0


def _run_trajectory_eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from photoloc.errors import ConfigError
    from photoloc.evaluate import format_trajectory_metrics
    from photoloc.trajeval import evaluate_trajectory_files

    if not (args.trajectory and args.reference):
        raise ConfigError("eval --trajectory EST.txt --reference GT.txt: give both (TUM trajectory files)")
    if args.map or args.data or args.overrides:
        raise ConfigError("eval --trajectory takes no --map / --data / settings: it compares two trajectory files")
    est = Path(args.trajectory)
    out = Path(args.out) if args.out else est.absolute().parent / f"{est.stem}-eval"
    m = evaluate_trajectory_files(est, args.reference, out, max_diff_s=args.max_diff, align=not args.no_align,
                                  rpe_delta=args.rpe_delta, rpe_unit=args.rpe_unit)
    print(f"{est.name} vs {Path(args.reference).name}: {format_trajectory_metrics(m)} (of {m['estimate_poses']} "
          f"estimated, {m['reference_poses']} reference poses)")
    print(f"wrote {out}/metrics.json and {out}/trajectory.png")
    return 0


# --- demo --------------------------------------------------------------------------------------------
def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="synthesise a scene (or use the real sample), train the cpu preset, evaluate")
    p.add_argument("--real", action="store_true",
                   help="use the real 7-Scenes sample ($PHOTOLOC_7SCENES_SAMPLE or ../shared/data/7scenes-sample)")
    p.add_argument("--out", default="runs/demo", help="folder for the data and the run (default: runs/demo)")
    p.add_argument("--quick", action="store_true", help="toy size: a smoke test in about a minute")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="training overrides")
    p.set_defaults(func=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from photoloc.demo import run_demo

    run_demo(real=args.real, out=args.out, quick=args.quick, overrides=list(args.overrides))
    return 0


# --- localize / export ---------------------------------------------------------------------------
def _add_localize(sub: argparse._SubParsersAction) -> None:
    from photoloc.choices import ENGINES

    p = sub.add_parser("localize", help="camera pose of each image, as JSON lines",
                       description="Prints one JSON object per image: image, position [x, y, z] (m), quaternion "
                                   "[w, x, y, z] (unit, w >= 0), pose (4x4 camera-to-world), engine. Images of "
                                   "another size are resized to the network's input size. Images that cannot "
                                   "be read (missing, corrupt, 16-bit) are reported on stderr and the exit "
                                   "status is 2; the others are still answered.")
    p.add_argument("--checkpoint", help="training checkpoint (RUN/checkpoints/final.pt)")
    p.add_argument("--map", help="localize against this map (`photoloc map build`); --checkpoint then gives the prior")
    p.add_argument("--intrinsics", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                   help="with --map: the query camera's intrinsics at the image's size (default: the map's camera)")
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--engine", default="auto", choices=ENGINES,
                   help="inference engine; auto = the fastest whose poses match eager fp32 (default)")
    p.add_argument("--batch-size", type=int, default=12)
    p.add_argument("--calibration", nargs="*", metavar="IMAGE", help="images for int8 calibration / the auto check")
    _add_localizer_options(p)
    p.set_defaults(func=_run_localize)


def _run_localize(args: argparse.Namespace) -> int:
    import json

    if args.map:
        return _run_map_localize(args)
    if not args.checkpoint:
        from photoloc.errors import ConfigError

        raise ConfigError("localize: give --checkpoint (the regressor), --map (the map localizer), or both")
    from photoloc.export import localize_files

    failed = 0
    for row in localize_files(args.checkpoint, args.images, engine=args.engine, batch_size=args.batch_size,
                              calibration_paths=args.calibration, skip_bad=True):
        if "error" in row:  # the good images are still answered; the bad ones are reported, exit 2
            failed += 1
            print(f"photoloc localize: error: {row['error']}", file=sys.stderr)
        else:
            print(json.dumps(row), flush=True)
    return _localize_exit(failed, len(args.images))


def _localize_exit(failed: int, total: int) -> int:
    """`localize`'s exit status: 0, or 2 with a summary when some images had no pose."""
    if failed:
        print(f"photoloc localize: {failed} of {total} images could not be read (no pose for them)", file=sys.stderr)
        return 2
    return 0


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a checkpoint for deployment (ONNX, fp32 or int8)")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--format", default="onnx", choices=["onnx"])
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "int8"])
    p.add_argument("--out", help="output file (default: next to the checkpoint, <name>.<precision>.onnx)")
    p.add_argument("--calibration", nargs="*", metavar="IMAGE",
                   help="int8 calibration images (default: 32 training frames of the checkpoint's data)")
    p.set_defaults(func=_run_export)


def _run_export(args: argparse.Namespace) -> int:
    from pathlib import Path

    from photoloc.checkpoint import Checkpoint
    from photoloc.errors import DataError
    from photoloc.export import export_onnx

    path = Path(args.checkpoint)
    out = Path(args.out) if args.out else path.with_name(f"{path.stem}.{args.precision}.onnx")
    if args.out and not out.parent.is_dir():  # checked before the slow export; the library creates folders
        problem = "is a file, not a folder" if out.parent.exists() else "does not exist (create it first)"
        raise DataError(f"--out folder {problem}", out.parent)
    ckpt = Checkpoint.read(path)
    model = ckpt.build_model()
    calibration = None
    if args.precision == "int8":
        if args.calibration:
            from photoloc.export import read_images

            calibration = read_images(args.calibration)
        else:
            from photoloc.evaluate import checkpoint_store, spread_images

            calibration = spread_images(checkpoint_store(ckpt, "train"))
    path = export_onnx(model, out, precision=args.precision, calibration_images=calibration)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, {args.precision})")
    return 0


# --- map (photoloc.maploc) ---------------------------------------------------------------------------
def _add_map(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("map", help="build or inspect an RGB-D map for `localize --map` / `eval --map`")
    msub = p.add_subparsers(dest="map_command", required=True)
    b = msub.add_parser("build", help="keyframes, global descriptors and 3D keypoints of a split",
                        description="Builds MAP from a split of a 7-Scenes-layout scene (7-Scenes, `photoloc synth`, "
                                    "or your own recording with camera.json): keyframe colour, registered depth, "
                                    "poses, intrinsics, a global descriptor per keyframe and SIFT keypoints with "
                                    "their 3D world points. Format: docs/maploc.md.")
    b.add_argument("--data", required=True, help="dataset root (with --dataset tum/...: the recording's folder)")
    b.add_argument("--scene", help="scene name (7-Scenes layout: required)")
    _add_dataset_options(b)
    b.add_argument("--split", help="train | test | all (default: train; all with --poses estimate on a recording)")
    b.add_argument("--poses", choices=("recorded", "estimate"), default="recorded",
                   help="recorded: the data's own poses (default); estimate: ignore them and estimate every frame's "
                        "pose (photoloc.mapping: tracking, loop closure, pose graph, bundle adjustment); writes "
                        "MAP/trajectory.txt, mapping.json/.md and trajectory.png beside the map")
    b.add_argument("--out", required=True, help="map folder to write")
    b.add_argument("--checkpoint", help="global descriptors from this trained regressor (default: ImageNet Lite0)")
    b.add_argument("--every", type=int, default=1, help="keep every N-th frame as a keyframe (default: 1)")
    b.add_argument("--image-scale", type=float, default=0.5,
                   help="stored keyframe image/depth size relative to the frames, for refinement (default: 0.5)")
    b.add_argument("--max-keypoints", type=int, default=2000, help="SIFT keypoints per keyframe (default: 2000)")
    b.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality of the stored keyframes (default: 95)")
    b.add_argument("--jpeg-chroma", choices=("444", "420"), default="444",
                   help="JPEG chroma sampling of the stored keyframes (default: 444, full-resolution colour)")
    b.add_argument("--max-overlap", type=float, default=1.0,
                   help="drop a frame when this fraction of its view is seen by the last keyframe kept "
                        "(default: 1, keep every N-th)")
    b.add_argument("--readout", metavar="SECONDS|estimate",
                   help="the colour camera's rolling-shutter readout, top row to bottom, kept in the map for the "
                        "tracker: seconds (a Kinect v1: ~0.022), or 'estimate' (the mapper's estimate from the frames "
                        "alone, as --poses estimate makes it: a mapping's time); default: 0 (a global shutter) with "
                        "recorded poses, estimated with --poses estimate")
    b.add_argument("--overwrite", action="store_true",
                   help="replace a map whose arrays differ from what photoloc wrote (edited, damaged); a folder "
                        "holding files photoloc did not write is never replaced")
    b.set_defaults(func=_run_map_build)
    i = msub.add_parser("info", help="print a map's summary (every array checked against its SHA-256)")
    i.add_argument("map")
    i.add_argument("--verify", action="store_true", help="accepted for old scripts: every open verifies now")
    i.set_defaults(func=_run_map_info)


def _run_map_build(args: argparse.Namespace) -> int:
    from photoloc.maploc.map import build_scene_map

    store = None
    estimate = args.poses == "estimate"
    split = args.split or ("all" if estimate and args.dataset != "7scenes" else "train")
    if args.dataset != "7scenes":  # a recording read as it is, at its own colour size
        from photoloc.data.formats import open_dataset

        store = open_dataset(_data_config(args), split, native=True, require_poses=not estimate)
    elif not args.scene:
        from photoloc.errors import ConfigError

        raise ConfigError("map build: give --scene NAME (7-Scenes layout), or --dataset tum|scannet|nerfstudio|"
                          "rosbag")

    readout = args.readout
    if readout is not None and readout != "estimate":
        try:
            readout = float(readout)
        except ValueError:
            from photoloc.errors import ConfigError

            raise ConfigError(f"map build --readout: seconds or 'estimate', got {readout!r}") from None
    if readout == "estimate" and not estimate:  # the frames mapped once for their camera's readout
        from photoloc.maploc.map import scene_store
        from photoloc.mapping.mapper import estimate_readout

        store = store if store is not None else scene_store(args.data, args.scene, split)
        readout = estimate_readout(store, progress=True)
        print(f"rolling shutter: readout {1000 * readout:.1f} ms (estimated from the frames)")

    from photoloc.mapping.output import mapping_entry

    def build(frames, out, readout_s=readout if isinstance(readout, float) else 0.0):
        return build_scene_map(args.data, args.scene, out, split=split, checkpoint=args.checkpoint,
                               every=args.every, image_scale=args.image_scale, max_keypoints=args.max_keypoints,
                               overwrite=args.overwrite or estimate, store=frames, jpeg_quality=args.jpeg_quality,
                               jpeg_chroma=args.jpeg_chroma, max_overlap=args.max_overlap, readout_s=readout_s,
                               also=mapping_entry)  # a map made by --poses estimate is replaced, trajectory and all

    if estimate:
        from photoloc.mapping import map_and_write
        from photoloc.mapping.mapper import MapperConfig

        map_and_write(args.data, args.scene, split, args.out, build, store=store, overwrite=args.overwrite,
                      cfg=MapperConfig(readout_s=readout if isinstance(readout, float) else None))
        return 0
    built = build(store, args.out)
    print(built.summary())
    print(f"built in {built.manifest['build_seconds']:.1f} s")
    return 0


def _run_map_info(args: argparse.Namespace) -> int:
    from photoloc.maploc.map import Map

    print(Map.open(args.map).summary())
    return 0


def _add_localizer_options(p: argparse.ArgumentParser) -> None:
    """The stage switches of photoloc.maploc.LocalizerConfig, for `localize --map` and `eval --map`."""
    from photoloc.choices import REFINE_MODES

    g = p.add_argument_group("map localizer (with --map)")
    g.add_argument("--retrieval-k", type=int, default=5, help="keyframes by global descriptor (0: off; default 5)")
    g.add_argument("--prior-k", type=int, default=3, help="keyframes nearest the regressed pose (default 3)")
    g.add_argument("--no-pnp", action="store_true", help="skip matching + PnP")
    g.add_argument("--refine", default="fallback", choices=REFINE_MODES,
                   help="photometric refinement: off, only where PnP failed (default), or of every pose")
    g.add_argument("--min-inliers", type=int, default=20, help="PnP inliers needed (default 20)")
    g.add_argument("--trust-intrinsics", action="store_true",
                   help="take --intrinsics that are not the map's camera as right (checked with `photoloc "
                        "calibrate`); without it such answers are unsure")


def _intrinsics_matrix(args: argparse.Namespace):
    """--intrinsics FX FY CX CY as a 3x3 float64 K (None when not given; checked by MapLocalizer.prepare_query)."""
    if not args.intrinsics:
        return None
    import numpy as np

    fx, fy, cx, cy = args.intrinsics
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)


def _localizer_config(args: argparse.Namespace):
    from photoloc.errors import ConfigError
    from photoloc.maploc.localizer import LocalizerConfig

    if args.prior_k < 0:  # checked with or without a checkpoint (without one it is not used)
        raise ConfigError(f"--prior-k: must be a non-negative integer, got {args.prior_k}")
    return LocalizerConfig(retrieval_k=args.retrieval_k, prior_k=args.prior_k if args.checkpoint else 0,
                           pnp=not args.no_pnp, refine=args.refine, min_inliers=args.min_inliers,
                           prior_engine=getattr(args, "engine", "auto") or "auto",
                           trust_intrinsics=bool(getattr(args, "trust_intrinsics", False)))


def _run_map_localize(args: argparse.Namespace) -> int:
    import json

    from photoloc.data.images import read_color
    from photoloc.errors import DataError
    from photoloc.maploc.localizer import MapLocalizer

    localizer = MapLocalizer(args.map, args.checkpoint, _localizer_config(args))
    K = _intrinsics_matrix(args)
    failed = 0
    for path in args.images:  # as the regressor's localize: answer the good images, report the bad ones, exit 2
        try:
            image = read_color(path)
        except DataError as exc:
            failed += 1
            print(f"photoloc localize: error: {exc}", file=sys.stderr)
            continue
        print(json.dumps({"image": str(path), **localizer.localize(image, K).to_dict()}), flush=True)
    return _localize_exit(failed, len(args.images))


def _run_map_eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from photoloc.data.cache import FrameStore
    from photoloc.errors import ConfigError
    from photoloc.evaluate import format_table
    from photoloc.maploc.evaluate import evaluate_map
    from photoloc.maploc.localizer import MapLocalizer
    from photoloc.maploc.map import Map

    the_map = Map.open(args.map)
    source = the_map.manifest["source"]
    root, scene = args.data, args.scene
    W, H = source["size"]
    cfg = _localizer_config(args)
    if args.dataset != "7scenes":
        from photoloc.data.formats import open_dataset

        if not root:
            raise ConfigError("eval --map: give --data FOLDER (the recording to localize)")
        store = open_dataset(_data_config(args, width=int(W), height=int(H)), args.split)
    else:
        if not root or not scene:
            raise ConfigError("eval --map: give --data ROOT --scene NAME (the frames to localize)")
        from photoloc.data.frames import FrameSettings

        store = FrameStore.open(root, scene, args.split, FrameSettings(int(W), int(H), register_depth=True))
    if store.records and store.records[0].scene != source["scene"]:
        print(f"photoloc eval: warning: the map is of scene {source['scene']!r}, the queries of "
              f"{store.records[0].scene!r}: expect no confident answer", file=sys.stderr)
    map_dir = Path(args.map).absolute()  # the report goes next to the map, never inside it (a rebuild replaces it)
    suffix = "-track" if args.track else ""
    out = Path(args.out) if args.out else map_dir.parent / f"{map_dir.name}-eval-{args.split}{suffix}"
    if args.track:
        return _print_track_eval(args, the_map, store, out, cfg)
    metrics = evaluate_map(MapLocalizer(the_map, args.checkpoint, cfg), store, out)
    print(format_table(metrics))
    print("stages: " + ", ".join(f"{k} {v}" for k, v in metrics["stages"].items() if v)
          + f"; median latency {metrics['latency_ms']['total']['median_ms']:.0f} ms per query")
    _print_trajectory_metrics(metrics, out)
    print(f"wrote {out}/metrics.json, predictions.csv and plots: " + ", ".join(metrics["plots"]))
    return 0


# --- calibrate (photoloc.maploc.calibration) ------------------------------------------------------------
def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="estimate a camera's intrinsics from a few of its images against a map",
                       description="Matches IMAGEs (one camera, one size) against MAP, finds the focal with the "
                                   "most PnP inliers over a grid (0.6-1.6x the start), then fits the focal (the "
                                   "aspect ratio of the start kept) and principal point to the pooled inliers "
                                   "(no distortion). "
                                   "Prints FX FY CX CY (for --intrinsics) and writes them as a camera.json with "
                                   "--out (depth written as registered to colour: the map localizer reads the "
                                   "colour camera only).")
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--map", required=True, help="the map (`photoloc map build`)")
    p.add_argument("--intrinsics", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                   help="where to start, at the images' size (default: the map's camera)")
    p.add_argument("--out", help="write the estimate here as camera.json (photoloc.data.camera)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.set_defaults(func=_run_calibrate)


def _run_calibrate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from photoloc.data.camera import Calibration, Intrinsics, save_calibration
    from photoloc.data.images import read_color
    from photoloc.errors import ConfigError
    from photoloc.maploc.calibration import calibrate_images
    from photoloc.maploc.localizer import LocalizerConfig, MapLocalizer

    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not args.overwrite:
        raise ConfigError(f"{out}: exists; pass --overwrite to replace it")
    K = _intrinsics_matrix(args)
    images = [read_color(path) for path in args.images]
    found = calibrate_images(MapLocalizer(args.map, None, LocalizerConfig(prior_k=0)), images, K)
    h, w = images[0].shape[:2]
    estimate = Intrinsics(found.K[0, 0], found.K[1, 1], found.K[0, 2], found.K[1, 2], w, h)
    sd = found.sigma
    print(f"intrinsics at {w}x{h}: fx {estimate.fx:.1f} fy {estimate.fy:.1f} cx {estimate.cx:.1f} cy {estimate.cy:.1f}"
          f" (std {sd[1]:.1f} / {sd[1]:.1f} / {sd[2]:.1f} / {sd[3]:.1f} px; {found.frames} of {len(images)} frames, "
          f"{found.points} inliers, RMS {found.rms:.2f} px)")
    print(f"--intrinsics {estimate.fx:.2f} {estimate.fy:.2f} {estimate.cx:.2f} {estimate.cy:.2f}")
    if out is not None:
        print(f"wrote {save_calibration(Calibration.registered(estimate), out)}")
    return 0


# --- serve (photoloc.serve) ---------------------------------------------------------------------------
def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="the map localizer as a service: HTTP + WebSocket API and a live page",
                       description="Serves POST /localize, WebSocket /track, GET /map, /health, /metrics, /docs "
                                   "and the live page at / (docs/serve.md). Binds 127.0.0.1 unless --host is "
                                   "given; any other address needs --token (or $PHOTOLOC_TOKEN). SIGTERM/Ctrl-C "
                                   "finish the requests in flight and exit 0.")
    p.add_argument("--map", required=True, help="map folder (`photoloc map build`)")
    p.add_argument("--checkpoint", help="training checkpoint for the regressor prior")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000; 0: any free port, printed)")
    p.add_argument("--workers", type=int, default=1, help="processes sharing the port and the mapped map (default 1)")
    p.add_argument("--token", help="required bearer token (default: $PHOTOLOC_TOKEN; needed off loopback)")
    p.add_argument("--max-body-mb", type=float, default=16.0, help="largest upload or frame, MiB (default 16)")
    p.add_argument("--max-queue", type=int, default=32, help="queries allowed to wait; more get 503 (default 32)")
    p.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    p.add_argument("--trust-intrinsics", action="store_true",
                   help="take query intrinsics that are not the map's camera as right (else those answers are unsure)")
    p.set_defaults(func=_run_serve)


def _run_serve(args: argparse.Namespace) -> int:
    from photoloc.serve import serve

    return serve(args.map, args.checkpoint, host=args.host, port=args.port, workers=args.workers, token=args.token,
                 max_body_mb=args.max_body_mb, max_queue=args.max_queue, log_level=args.log_level,
                 trust_intrinsics=args.trust_intrinsics)


# --- track -------------------------------------------------------------------------------------------
def _add_tracker_options(p: argparse.ArgumentParser) -> None:
    """The settings of photoloc.maploc.tracker.TrackerConfig, for `track` and `eval --map --track`."""
    # the defaults are TrackerConfig's (None here: the tracker module loads OpenCV and torch, not needed for --help)
    from photoloc.choices import FEATURES, METHODS, MOTIONS

    g = p.add_argument_group("tracker (track, eval --map --track)",
                          "an option not given keeps photoloc.maploc.tracker.TrackerConfig's default (docs/maploc.md)")
    g.add_argument("--method", choices=METHODS, help="pose per frame")
    g.add_argument("--motion", choices=MOTIONS, help="prediction")
    g.add_argument("--anchor-every", type=int,
                   help="flow: re-match features every N frames (0: when needed)")
    g.add_argument("--track-keyframes", type=int, help="keyframes the tracker matches against")
    g.add_argument("--features", choices=FEATURES,
                   help="the anchor's features (sift: the map's; xfeat needs photoloc[xfeat])")
    g.add_argument("--in-line-anchor", action="store_true",
                   help="run the anchor in line, not beside the flow on a second thread (tracker.asynchronous=false:"
                        " slower, and the same answers run after run)")
    g.add_argument("--readout", type=float, metavar="SECONDS",
                   help="the camera's rolling-shutter readout the poses are unrolled with (default: the map's, "
                        "`map build --readout`; 0: off)")
    g.add_argument("--coast-frames", type=int, metavar="N",
                   help="frames in a row a failed frame keeps the flow's reference before the localizer is tried "
                        "(default 3; 0: relocalize at once)")
    g.add_argument("--fps", type=float, help="timestamps = index / FPS where the source has none (default 30)")


def _tracker(args: argparse.Namespace, localizer):
    from photoloc.maploc.tracker import Tracker, TrackerConfig

    given = {"method": args.method, "motion": args.motion, "anchor_every": args.anchor_every,
             "keyframes": args.track_keyframes, "features": args.features,
             "asynchronous": False if args.in_line_anchor else None, "readout_s": args.readout,
             "coast_frames": args.coast_frames}
    cfg = TrackerConfig(**{name: value for name, value in given.items() if value is not None})
    return Tracker(localizer, cfg)


def _print_track_eval(args: argparse.Namespace, the_map, store, out, cfg) -> int:
    from photoloc.evaluate import format_table, format_trajectory_metrics
    from photoloc.maploc.localizer import MapLocalizer
    from photoloc.maploc.stream import evaluate_tracker

    tracker = _tracker(args, MapLocalizer(the_map, args.checkpoint, cfg))
    metrics = evaluate_tracker(tracker, store, out, fps=args.fps or 30.0)
    print(format_table(metrics))
    print("states: " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in metrics["states"].items())
          + f"; median latency {metrics['latency_ms']['total']['median_ms']:.1f} ms, p99 "
          f"{metrics['latency_ms']['total']['p99_ms']:.1f} ms; {metrics['frames_per_second']:.1f} frames/s"
          + (f"; unrolled for a {1000 * metrics['readout_s']:.0f} ms rolling shutter" if metrics["readout_s"] else ""))
    for sequence, m in metrics["trajectory_metrics"].items():
        print(f"{sequence}: {format_trajectory_metrics(m)}")
    print(f"wrote {out}/metrics.json, predictions.csv, trajectory_*.txt and plots: " + ", ".join(metrics["plots"]))
    return 0


def _add_track(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("track", help="track a camera stream against a map: a pose per frame as JSON lines",
                       description="Track SOURCE (a folder of images sorted by name, a video file, or --data ROOT "
                                   "--scene NAME [--split test]: each sequence in order) against MAP. One JSON line "
                                   "per frame on stdout (pose camera-to-world, state tracking / relocalized / lost, "
                                   "confidence, ms per stage); --trajectory FILE writes the TUM trajectory "
                                   "(`timestamp tx ty tz qx qy qz qw`; with several sequences FILE.SEQUENCE.txt). "
                                   "Ctrl-C writes the trajectory so far and exits 130.")
    p.add_argument("source", nargs="?", help="a folder of images or a video file")
    p.add_argument("--map", required=True, help="the map (`photoloc map build`)")
    p.add_argument("--checkpoint", help="a regressor for the relocalization's prior (optional)")
    p.add_argument("--data", help="a 7-Scenes-layout root instead of SOURCE")
    p.add_argument("--scene", help="the scene under --data")
    p.add_argument("--split", default="test", help="train | test | all with --data (default test)")
    p.add_argument("--trajectory", help="write the TUM trajectory here")
    p.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                   help="the stream's camera at its size (default: the map's camera, frames resized to its size)")
    _add_localizer_options(p)
    _add_tracker_options(p)
    p.set_defaults(func=_run_track)


def _track_sources(args: argparse.Namespace, localizer, K, passed_over: list) -> list:
    """`track`'s streams: [(sequence name, frames)] from --data ROOT --scene NAME or from SOURCE (a folder or a
    video); files that are not colour frames go to passed_over (the first few named on stderr)."""
    from pathlib import Path

    from photoloc.errors import ConfigError
    from photoloc.maploc.stream import IMAGE_SUFFIXES, open_source, store_sequences

    if args.data:
        if not args.scene:
            raise ConfigError("track --data: give --scene NAME")
        from photoloc.data.cache import FrameStore
        from photoloc.data.frames import FrameSettings

        W, H = localizer.map.source_size
        store = FrameStore.open(args.data, args.scene, args.split, FrameSettings(W, H, register_depth=True))
        return list(store_sequences(store, args.fps or 30.0))

    def skipped(path: Path) -> None:  # the first few named, then counted (a 7-Scenes folder has 2 per frame)
        passed_over.append(path)
        if len(passed_over) <= 3:
            what = "not a colour frame" if path.suffix.lower() in IMAGE_SUFFIXES else "not an image file"
            print(f"photoloc track: {path}: {what} ({path.suffix or 'no suffix'}), skipped", file=sys.stderr)

    return [(Path(args.source).stem, open_source(args.source, args.fps, K, skipped))]


def _write_tracks(trajectory: str | None, written: dict, sequences: int) -> None:
    """--trajectory: each sequence's poses as a TUM file (TRAJ, or TRAJ.<sequence>.txt for several)."""
    if not trajectory:
        return
    from pathlib import Path

    import numpy as np

    from photoloc.data.tum import write_trajectory  # here: it loads scipy (~0.5 s), only a trajectory needs it

    target = Path(trajectory)
    for sequence, (times, poses) in written.items():
        path = target if sequences == 1 else target.with_name(f"{target.stem}.{sequence}{target.suffix}")
        if times:
            write_trajectory(path, np.array(times), np.stack(poses), f"photoloc track {sequence}")
            print(f"photoloc track: wrote {path} ({len(times)} poses)", file=sys.stderr)


def _run_track(args: argparse.Namespace) -> int:
    import json

    from photoloc.errors import ConfigError, DataError
    from photoloc.maploc.localizer import MapLocalizer
    from photoloc.maploc.stream import check_fps

    if bool(args.source) == bool(args.data):
        raise ConfigError("track: give SOURCE (a folder or a video) or --data ROOT --scene NAME, not both")
    check_fps(args.fps)  # before the map loads and any frame is tracked
    if args.trajectory:
        from photoloc.data.files import check_output_file

        check_output_file(args.trajectory, "--trajectory")
    K = _intrinsics_matrix(args)
    localizer = MapLocalizer(args.map, args.checkpoint, _localizer_config(args))
    tracker = _tracker(args, localizer)
    passed_over: list = []
    sequences = _track_sources(args, localizer, K, passed_over)
    written: dict[str, tuple[list, list]] = {}
    failed = 0
    try:
        for sequence, frames in sequences:
            tracker.reset()
            times, poses = written.setdefault(sequence, ([], []))
            for index, frame in enumerate(frames):
                if frame.error:
                    failed += 1
                    print(f"photoloc track: error: {frame.error}", file=sys.stderr)
                    continue
                try:
                    result = tracker.track(frame.image, frame.timestamp, frame.K)
                except DataError as exc:  # out of order, another size: name the file and its index, go on
                    failed += 1
                    print(f"photoloc track: error: {frame.name} (frame {index} of {sequence}): {exc}",
                          file=sys.stderr)
                    continue
                times.append(frame.timestamp)
                poses.append(result.pose)
                print(json.dumps({"frame": frame.name, "sequence": sequence, **result.to_dict()}), flush=True)
    except KeyboardInterrupt:
        _write_tracks(args.trajectory, written, len(sequences))
        print("photoloc track: interrupted (SIGINT); the trajectory so far was written", file=sys.stderr)
        return 130
    finally:
        tracker.close()  # the asynchronous anchor's thread
    _write_tracks(args.trajectory, written, len(sequences))
    if len(passed_over) > 3:
        print(f"photoloc track: {len(passed_over) - 3} more files that are not colour frames were skipped",
              file=sys.stderr)
    if failed:
        print(f"photoloc track: {failed} frames had no pose (see the errors above)", file=sys.stderr)
        return 2
    return 0


# --- recordings as they are (photoloc.data.formats: tum, scannet, nerfstudio, rosbag) -------------------
def _datasets() -> list[str]:
    from photoloc.choices import DATASETS

    return list(DATASETS)


def _add_dataset_options(p: argparse.ArgumentParser) -> None:
    """--dataset and data.* key=value settings, for the commands that open frames without a training config."""
    p.add_argument("--dataset", default="7scenes", choices=_datasets(),
                   help="how --data is laid out (default 7scenes; tum, scannet, nerfstudio, rosbag: docs/data.md)")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="data.* settings, e.g. data.recording.calibration=fr1 data.recording.block_s=4")


def _data_config(args: argparse.Namespace, **fields):
    """The DataConfig of --data/--scene/--dataset and the data.* overrides (validated as in training)."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from photoloc.config import DataConfig
    from photoloc.errors import ConfigError

    items = []
    for item in getattr(args, "overrides", None) or []:
        key, _, value = item.partition("=")
        if not key.startswith("data."):
            raise ConfigError(f"{item!r}: only data.* settings apply here")
        items.append(f"{key[len('data.'):]}={value}")
    base = {"root": str(args.data or ""), "scene": str(getattr(args, "scene", None) or ""), "dataset": args.dataset,
            **fields}
    try:
        merged = OmegaConf.merge(OmegaConf.structured(DataConfig), base, OmegaConf.from_dotlist(items))
        return OmegaConf.to_object(merged)
    except OmegaConfBaseException as exc:
        raise ConfigError(f"bad data setting: {exc}".splitlines()[0]) from None


def _print_trajectory_metrics(metrics: dict, out) -> None:
    from photoloc.evaluate import format_trajectory_metrics

    for seq, m in (metrics.get("trajectory") or {}).items():
        if m.get("pairs"):
            print(f"{seq}: {format_trajectory_metrics(m)}")
    if metrics.get("trajectory"):
        print(f"TUM-format trajectories in {out}: evo_ape tum {out}/trajectory_SEQ.groundtruth.txt "
              f"{out}/trajectory_SEQ.estimate.txt")


def _add_info(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="what a recording holds: frames, pairs, time span, path, intrinsics, depth",
                       description="Reads --data as --dataset says and prints per recording the frames kept and "
                                   "skipped (why), the training pairs kept and skipped, the time span, the path "
                                   "length, the intrinsics and the depth coverage and range.")
    p.add_argument("--data", required=True, help="the recording's folder (or a folder of recordings)")
    p.add_argument("--scene", help="a sub-folder of --data")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    _add_dataset_options(p)
    p.set_defaults(func=_run_info)


def _run_info(args: argparse.Namespace) -> int:
    import json

    from photoloc.choices import FORMATS
    from photoloc.data.inspect import describe, format_description
    from photoloc.errors import ConfigError

    if args.dataset not in FORMATS:
        raise ConfigError(f"info: give --dataset {'|'.join(FORMATS)}")
    info = describe(_data_config(args))
    print(json.dumps(info, indent=2) if args.json else format_description(info))
    return 0


def _add_import(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import", help="copy a recording into the 7-Scenes layout with camera.json",
                       description="Reads SRC with the FORMAT reader and writes OUT as a 7-Scenes-layout scene: "
                                   "per recording its train and its test frames (data.recording time blocks) as two "
                                   "seq-NN folders (frame-XXXXXX.color.png, .depth.png in mm, .pose.txt camera-to-"
                                   "world of the colour camera) listed in TrainSplit.txt / TestSplit.txt, camera.json "
                                   "(depth registered), a TUM trajectory per sequence and import.json. Written whole "
                                   "or not at all (docs/data.md).")
    from photoloc.choices import FORMATS

    p.add_argument("format", choices=list(FORMATS))
    p.add_argument("src", help="the recording's folder (or a folder of recordings)")
    p.add_argument("out", help="the scene folder to write (must not exist unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if photoloc import wrote it")
    p.add_argument("--poses", metavar="TRAJECTORY",
                   help="the poses from this TUM trajectory file (e.g. MAP/trajectory.txt of `photoloc map build "
                        "--poses estimate`), interpolated at each frame's time: data.recording.poses")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="data.recording.* settings")
    p.set_defaults(func=_run_import)


def _run_import(args: argparse.Namespace) -> int:
    from pathlib import Path

    from photoloc.data.inspect import import_recordings

    args.data, args.dataset, args.scene = args.src, args.format, None
    if args.poses:
        args.overrides = list(args.overrides) + [f"data.recording.poses={Path(args.poses).absolute()}"]
    out = import_recordings(_data_config(args), args.out, overwrite=args.overwrite)
    print(f"photoloc import: wrote {out} (7-Scenes layout + camera.json); train with "
          f"photoloc train --data {out.parent} --scene {out.name} --out RUN")
    return 0


# --- main --------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="photoloc", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_synth(sub)
    _add_train(sub)
    _add_eval(sub)
    _add_demo(sub)
    _add_localize(sub)
    _add_export(sub)
    _add_map(sub)
    _add_track(sub)
    _add_calibrate(sub)
    _add_info(sub)
    _add_import(sub)
    _add_serve(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    command = "start-up"
    try:  # Ctrl-C while a command loads its libraries is handled like anywhere else
        parser = build_parser()
        # key=value overrides may stand anywhere among the options (argparse alone takes them in one run)
        args, extra = parser.parse_known_args(argv)
        command = args.command
        if extra:
            if hasattr(args, "overrides") and all("=" in e and not e.startswith("-") for e in extra):
                args.overrides = list(args.overrides) + extra
            else:
                parser.error(f"unrecognized arguments: {' '.join(extra)}")
        return int(args.func(args) or 0)
    except Interrupted as exc:  # a checkpoint was written; exit 128 + signal as a killed process would
        print(f"photoloc {command}: interrupted by {exc}", file=sys.stderr)
        return exc.exit_code
    except PhotolocError as exc:
        print(f"photoloc {command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # training catches its signals itself; elsewhere no output is kept half-written
        print(f"photoloc {command}: interrupted (SIGINT); no partial output was left", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
