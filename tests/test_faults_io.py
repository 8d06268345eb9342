"""Fault injection on the data and file paths (issue 11): full disks, killed processes, damaged caches, odd
images, wrong split / camera / pose files. Real files and real processes: a full disk is a small tmpfs
(mounted when the tests run as root, else skipped with the reason), kills are SIGKILL of child processes."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from photoloc.cli import main
from photoloc.data.cache import FrameStore
from photoloc.data.camera import load_calibration
from photoloc.data.frames import FrameSettings
from photoloc.data.images import read_color, read_colors
from photoloc.data.sevenscenes import list_frames, load_frame, read_depth_mm, read_pose
from photoloc.data.synth import SynthConfig, write_scene
from photoloc.errors import DataError
from photoloc.evaluate import Predictions, write_report
from photoloc.models import PoseRegressor

REPO = Path(__file__).resolve().parents[1]
SCENE = "room"
SETTINGS = FrameSettings(80, 60)  # a cache entry of the 24 training frames: ~0.6 MB
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


# --- fixtures ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene_template(tmp_path_factory) -> Path:
    """A synthetic 160x120 scene: seq-01/02 train, seq-03 test, 12 frames each (photoloc synth's layout)."""
    root = tmp_path_factory.mktemp("synth")
    write_scene(root, SCENE, SynthConfig(width=160, height=120, sequences=3, frames=12, test_sequences=(3,)), seed=0)
    return root


@pytest.fixture
def data(scene_template, tmp_path) -> Path:
    """A private copy of the scene (tests damage it)."""
    root = tmp_path / "data"
    shutil.copytree(scene_template, root)
    return root


@contextlib.contextmanager
def _tmpfs(path: Path, size: str):
    if os.geteuid() != 0:
        pytest.skip("a full disk needs a tmpfs mount: run the tests as root")
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs ({done.stderr.strip() or done.returncode})")
    try:
        yield path
    finally:  # a scanner of /tmp may hold the mount busy for a moment: retry, then detach it lazily
        for attempt in range(5):
            if not os.path.ismount(path):
                break
            subprocess.run(["umount", str(path)] if attempt < 3 else ["umount", "-l", str(path)],
                           capture_output=True)
            time.sleep(0.1 * attempt)
        assert not os.path.ismount(path), f"cannot unmount the test tmpfs {path}"


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB file system (tmpfs) at tmp_path/disk."""
    with _tmpfs(tmp_path / "disk", "1m") as path:
        yield path


def _run(code: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code, *args], env=ENV, capture_output=True, text=True,
                          timeout=timeout)


_BUILD = """
import sys
from photoloc.data.cache import FrameStore
from photoloc.data.frames import FrameSettings
from photoloc.errors import DataError
try:
    FrameStore.open(sys.argv[1], "room", "train", FrameSettings(int(sys.argv[3]), int(sys.argv[4])),
                    cache_dir=sys.argv[2], progress=False)
except DataError as exc:
    print(exc, file=sys.stderr)
    sys.exit(3)
"""


def _png(path: Path, ihdr: bytes, idat: bytes) -> Path:
    """A PNG file written chunk by chunk (headers Pillow would not write: huge sizes, 16-bit RGB)."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return path


def _bomb_png(path: Path, width: int = 20000, height: int = 20000) -> Path:
    """A tiny PNG whose header claims width x height RGB pixels (a decompression bomb)."""
    return _png(path, struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0), zlib.compress(b"\0" * 64))


def _odd_images(folder: Path, source: Path) -> dict[str, Path]:
    """16-bit greyscale, decompression bomb and truncated versions of the colour image `source`."""
    rgb = np.asarray(Image.open(source).convert("RGB"))
    grey16 = folder / "grey16.png"
    Image.fromarray((rgb.mean(axis=2) * 257).astype(np.uint16)).save(grey16)
    assert Image.open(grey16).mode.startswith("I;16")
    truncated = folder / "truncated.png"
    data = source.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    return {"grey16": grey16, "bomb": _bomb_png(folder / "bomb.png"), "truncated": truncated}


# --- the one image reader ------------------------------------------------------------------------------
@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")  # Pillow warns, read_color refuses
def test_image_reader_rules(data, tmp_path):
    source = data / SCENE / "seq-01" / "frame-000000.color.png"
    good = read_color(source)
    assert good.dtype == np.uint8 and good.shape == (120, 160, 3) and good.flags.writeable
    odd = _odd_images(tmp_path, source)
    for kind, word in (("grey16", "16-bit greyscale"), ("bomb", "decompression bomb"), ("truncated", "truncated")):
        with pytest.raises(DataError, match=word) as info:
            read_color(odd[kind])
        assert str(info.value).startswith(str(odd[kind]))
    depth = _png(tmp_path / "depth-bomb.png", struct.pack(">IIBBBBB", 20000, 20000, 16, 0, 0, 0, 0), b"")
    with pytest.raises(DataError, match="decompression bomb") as info:  # the depth reader too
        read_depth_mm(depth)
    assert str(info.value).startswith(str(depth))
    # 8-bit grey and palette images are converted, not refused
    Image.fromarray(good[..., 0]).save(tmp_path / "grey8.png")
    np.testing.assert_array_equal(read_color(tmp_path / "grey8.png"), np.repeat(good[..., :1], 3, axis=2))
    Image.fromarray(good).convert("P").save(tmp_path / "palette.png")
    assert read_color(tmp_path / "palette.png").shape == good.shape
    # a bomb just above Pillow's warning limit (not its error limit) is refused too, before decoding
    with pytest.raises(DataError, match="decompression bomb"):
        read_color(_bomb_png(tmp_path / "bomb2.png", 10000, 9000))
    Image.new("CMYK", (8, 6)).save(tmp_path / "cmyk.jpg")
    with pytest.raises(DataError, match="CMYK"):
        read_color(tmp_path / "cmyk.jpg")
    # a 16-bit-per-channel RGB PNG is colour: Pillow keeps the high byte of each channel
    rgb16 = (good[:4, :5].astype(np.uint16) * 257 + 3).astype(">u2")  # PNG samples are big-endian
    rows = b"".join(b"\0" + row.tobytes() for row in rgb16)
    _png(tmp_path / "rgb16.png", struct.pack(">IIBBBBB", 5, 4, 16, 2, 0, 0, 0), zlib.compress(rows))
    np.testing.assert_array_equal(read_color(tmp_path / "rgb16.png"), good[:4, :5])
    with pytest.raises(DataError, match="not found"):
        read_color(tmp_path / "missing.png")
    with pytest.raises(DataError, match="folder"):
        read_color(tmp_path)
    good_list, bad = read_colors([source, tmp_path / "missing.png", odd["grey16"], source])
    assert [i for i, _ in good_list] == [0, 3] and [i for i, _ in bad] == [1, 2]
    assert "missing.png" in str(bad[0][1]) and "grey16.png" in str(bad[1][1])


@pytest.mark.parametrize("kind", ["grey16", "bomb", "truncated"])
def test_training_refuses_odd_images(data, tmp_path, kind):
    target = data / SCENE / "seq-02" / "frame-000005.color.png"
    odd = _odd_images(tmp_path, target)
    shutil.copyfile(odd[kind], target)
    cache = tmp_path / "cache"
    with pytest.raises(DataError) as info:
        FrameStore.open(data, SCENE, "train", SETTINGS, cache_dir=cache, progress=False)
    assert str(info.value).startswith(str(target))
    assert not any(cache.iterdir())  # the failed build removed its temporary folder


def test_localize_answers_good_images_and_reports_bad_ones(data, tmp_path, capsys):
    torch.manual_seed(0)
    net = PoseRegressor("resnet18", pretrained=None, input_size=(60, 80))
    ckpt = tmp_path / "ck.pt"
    torch.save({"model_config": net.config(), "model": net.state_dict()}, ckpt)
    good = data / SCENE / "seq-03" / "frame-000000.color.png"
    odd = _odd_images(tmp_path, good)
    missing = tmp_path / "missing.png"
    images = [good, missing, odd["grey16"], odd["bomb"], odd["truncated"], good]
    rc = main(["localize", "--checkpoint", str(ckpt), "--engine", "eager", *map(str, images)])
    out, err = capsys.readouterr()
    assert rc == 2
    rows = [json.loads(line) for line in out.splitlines()]
    assert [r["image"] for r in rows] == [str(good), str(good)]
    assert np.allclose(rows[0]["position"], rows[1]["position"]) and len(rows[0]["quaternion"]) == 4
    for path in images[1:5]:
        assert f"error: {path}: " in err
    assert "4 of 6 images could not be read" in err
    with torch.no_grad():  # a diverged model: its NaN pose is an error, not an answer
        net.fc_position.bias.fill_(float("nan"))
    torch.save({"model_config": net.config(), "model": net.state_dict()}, ckpt)
    assert main(["localize", "--checkpoint", str(ckpt), "--engine", "eager", str(good)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and f"error: {good}: the model gave a non-finite pose" in err


# --- full disk -------------------------------------------------------------------------------------------
def test_cache_build_on_a_full_disk_is_an_error_not_a_bus_error(data, small_disk):
    cache = small_disk / "cache"
    done = _run(_BUILD, str(data), str(cache), "160", "120")  # ~2.3 MB on a 1 MiB disk
    assert done.returncode == 3, (done.returncode, done.stderr[-2000:])  # SIGBUS was -7
    assert str(cache) in done.stderr and "needs 2." in done.stderr and "free" in done.stderr
    assert list(cache.iterdir()) == []
    done = _run(_BUILD, str(data), str(cache), "40", "30")  # a smaller entry still fits
    assert done.returncode == 0, done.stderr[-2000:]
    assert len([p for p in cache.iterdir() if not p.name.startswith(".")]) == 1


def test_stale_entry_gives_way_when_the_disk_is_short(data, small_disk):
    cache = small_disk / "cache"
    old = FrameStore.open(data, SCENE, "train", SETTINGS, cache_dir=cache, progress=False).cache_path  # 0.6 MB
    pose = data / SCENE / "seq-01" / "frame-000002.pose.txt"
    pose.write_text(pose.read_text())  # a new mtime: the entry is stale; a new one does not fit beside it
    new = FrameStore.open(data, SCENE, "train", SETTINGS, cache_dir=cache, progress=False).cache_path
    assert new != old and not old.exists() and [p for p in cache.iterdir()] == [new]


def test_cache_build_when_the_disk_fills_during_the_build(data, small_disk, monkeypatch):
    """The free-space check passes (another writer fills the disk later): the up-front allocation gets ENOSPC."""
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=10**12))
    cache = small_disk / "cache"
    with pytest.raises(DataError, match="no space left") as info:
        FrameStore.open(data, SCENE, "train", FrameSettings(160, 120), cache_dir=cache, progress=False)
    assert str(info.value).startswith(str(cache))
    assert list(cache.iterdir()) == []


def test_killed_cache_build_is_pruned_by_the_next_build(data, small_disk):
    cache = small_disk / "cache"
    # frame 0's colour file is a FIFO: the build blocks there after allocating its files, then is killed
    blocked = data / SCENE / "seq-01" / "frame-000000.color.png"
    content = blocked.read_bytes()
    blocked.unlink()
    os.mkfifo(blocked)
    child = subprocess.Popen([sys.executable, "-c", _BUILD, str(data), str(cache), "80", "60"], env=ENV,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not list(cache.glob(".*.tmp-*/K.npy")):
            if child.poll() is not None:
                pytest.fail(f"the build ended (rc {child.returncode}) before blocking: {child.stderr.read()}")
            assert time.monotonic() < deadline, "the build did not start within 60 s"
            time.sleep(0.05)
        time.sleep(0.2)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    leftover = list(cache.glob(".*.tmp-*"))
    assert len(leftover) == 1 and shutil.disk_usage(small_disk).free < 600_000  # it holds the space
    blocked.unlink()
    blocked.write_bytes(content)
    store = FrameStore.open(data, SCENE, "train", SETTINGS, cache_dir=cache, progress=False)  # fits only if pruned
    assert not leftover[0].exists() and store.cache_path.parent == cache
    np.testing.assert_array_equal(store.frame(0).image, load_frame(store.records[0], settings=SETTINGS).image)


def test_synth_on_a_full_disk(small_disk, capsys):
    rc = main(["synth", str(small_disk / "d"), "--scene", SCENE, "--width", "160", "--height", "120",
               "--sequences", "2", "--frames", "20"])
    err = capsys.readouterr().err
    assert rc == 2 and str(small_disk / "d") in err and "needs" in err and "free" in err
    assert list((small_disk / "d").iterdir()) == []


def test_killed_synth_leftover_is_removed_by_the_next_run(tmp_path):
    root = tmp_path / "root"
    child = subprocess.Popen([sys.executable, "-m", "photoloc.cli", "synth", str(root), "--scene", SCENE,
                              "--width", "160", "--height", "120", "--sequences", "3", "--frames", "60"],
                             env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not (root.exists() and list(root.glob(f".{SCENE}.partial-*/seq-01/*.png"))):
            assert child.poll() is None, f"synth ended (rc {child.returncode}) before it was killed"
            assert time.monotonic() < deadline, "synth wrote no frame within 60 s"
            time.sleep(0.05)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    leftover = list(root.glob(f".{SCENE}.partial-*"))
    assert len(leftover) == 1 and not (root / SCENE).exists()
    write_scene(root, SCENE, SynthConfig(width=32, height=24, sequences=2, frames=2), seed=0)
    assert not leftover[0].exists() and len(list_frames(root, SCENE, "all")) == 4


def test_export_out_folder_and_full_disk(tmp_path, small_disk, capsys):
    net = PoseRegressor("resnet18", pretrained=None, input_size=(60, 80))
    ckpt = tmp_path / "ck.pt"
    torch.save({"model_config": net.config(), "model": net.state_dict()}, ckpt)
    (tmp_path / "afile").write_text("")
    for out, word in ((tmp_path / "nowhere" / "m.onnx", "does not exist"), (tmp_path / "afile" / "m.onnx", "is a file"),
                      (small_disk / "m.onnx", "no space left")):
        assert main(["export", "--checkpoint", str(ckpt), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert f"error: {out.parent}: " in err and word in err, err
    assert list(small_disk.iterdir()) == []


def _predictions(n: int = 30) -> Predictions:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pos = rng.normal(size=(n, 3))
    return Predictions(positions=pos + 0.1, quaternions=q, gt_positions=pos, gt_quaternions=q,
                       sequences=["seq-03"] * n, frames=list(range(n)))


def test_eval_report_on_a_full_disk_keeps_the_previous_report(small_disk, monkeypatch):
    out = small_disk / "eval"
    write_report(_predictions(), out, title="first")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(before) == {"metrics.json", "predictions.csv", "trajectory_seq-03.png", "error_cdf.png",
                           "trajectory_seq-03.estimate.txt", "trajectory_seq-03.groundtruth.txt"}
    filler = small_disk / "filler"
    free = shutil.disk_usage(small_disk).free
    filler.write_bytes(b"\0" * (free - 20_000))
    with pytest.raises(DataError, match="no space left") as info:  # refused before writing (exact size known)
        write_report(_predictions(40), out, title="second")
    assert str(out) in str(info.value) and "needs" in str(info.value)
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=10**12))
    with pytest.raises(DataError, match="no space left"):  # the check passed: ENOSPC while writing
        write_report(_predictions(40), out, title="second")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # old report intact, no temporaries
    filler.unlink()
    monkeypatch.undo()
    diverged = _predictions(5)
    diverged.positions[2] = np.nan
    assert write_report(diverged, small_disk / "nan")["nonfinite_predictions"] == 1
    (small_disk / "afile").write_text("")
    with pytest.raises(DataError, match="afile"):
        write_report(_predictions(), small_disk / "afile" / "eval")


# --- silently wrong data -------------------------------------------------------------------------------
def test_empty_or_missing_sequence_folder_is_refused(data):
    seq = data / SCENE / "seq-02"
    for f in seq.iterdir():
        f.unlink()
    with pytest.raises(DataError, match="holds no frames") as info:
        list_frames(data, SCENE, "train")
    assert str(info.value).startswith(str(seq))
    seq.rmdir()
    with pytest.raises(DataError, match="not found") as info:
        FrameStore.open(data, SCENE, "train", SETTINGS, use_cache=False)
    assert str(info.value).startswith(str(seq))


@pytest.mark.parametrize("key, value, word", [("cx", -5000, "cx = -5000 lies outside the image"),
                                              ("cy", 1e6, "cy = 1e\\+06 lies outside"),
                                              ("fx", 0.5, "fx = 0.5 px gives a field of view"),
                                              ("fy", 1e7, "fy = 1e\\+07 px"),
                                              ("fx", -131.25, "positive")])
def test_absurd_intrinsics_are_refused(data, key, value, word):
    path = data / SCENE / "camera.json"
    cam = json.loads(path.read_text())
    for part in ("color", "depth"):
        cam[part][key] = value
    path.write_text(json.dumps(cam))
    with pytest.raises(DataError, match=word) as info:
        FrameStore.open(data, SCENE, "train", SETTINGS, use_cache=False)
    assert str(info.value).startswith(f"{path}: 'color'")


def test_byte_order_marks_are_accepted(data):
    expected = [r.name for r in list_frames(data, SCENE, "train")]
    for name in ("TrainSplit.txt", "camera.json", "seq-01/frame-000003.pose.txt"):
        path = data / SCENE / name
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert [r.name for r in list_frames(data, SCENE, "train")] == expected
    assert load_calibration(data / SCENE).color.width == 160
    assert np.isfinite(read_pose(data / SCENE / "seq-01" / "frame-000003.pose.txt")).all()


def test_nan_in_cached_poses_rebuilds_the_entry_and_nan_in_a_pose_file_is_refused(data, tmp_path):
    cache = tmp_path / "cache"
    store = FrameStore.open(data, SCENE, "train", SETTINGS, cache_dir=cache, progress=False)
    expected = store.poses()
    poses = np.load(store.cache_path / "poses.npy", mmap_mode="r+")
    poses[3] = np.nan
    poses.flush()
    del poses
    again = FrameStore.open(data, SCENE, "train", SETTINGS, cache_dir=cache, progress=False)
    np.testing.assert_array_equal(again.poses(), expected)
    pose_file = data / SCENE / "seq-02" / "frame-000004.pose.txt"
    pose_file.write_text(pose_file.read_text().replace(pose_file.read_text().split()[3], "inf", 1))
    with pytest.raises(DataError, match="NaN or infinite") as info:
        FrameStore.open(data, SCENE, "train", SETTINGS, cache_dir=cache, progress=False)
    assert str(info.value).startswith(str(pose_file))


def test_map_build_on_a_full_disk(data, tmp_path, capsys, monkeypatch):
    """4 keyframes: their images and depth (96 kB) pass the free-space check, the keypoints then fill the disk."""
    monkeypatch.setenv("PHOTOLOC_CACHE", str(tmp_path / "cache"))
    with _tmpfs(tmp_path / "disk", "200k") as disk:
        out = disk / "room.map"
        assert main(["map", "build", "--data", str(data), "--scene", SCENE, "--out", str(out), "--every", "6"]) == 2
        err = capsys.readouterr().err
        assert f"error: {disk}: no space left on the device for the map room.map" in err, err
        assert list(disk.iterdir()) == []  # its partial folder removed


def test_robotcar_synth_on_a_full_disk_and_a_dead_partial(small_disk):
    from photoloc.data.synth.robotcar import RobotCarSynthConfig, write_robotcar

    root = small_disk / "rc"
    root.mkdir()
    gone = subprocess.Popen(["true"])
    gone.wait()  # its pid is no longer alive: the folder below is a killed writer's leftover
    leftover = root / f".street-01.partial-{socket.gethostname()}-{gone.pid}"
    leftover.mkdir()
    (leftover / "big.bin").write_bytes(b"\0" * 100_000)
    with pytest.raises(DataError, match="no space left on the device for the traversal street-01") as info:
        write_robotcar(root, "street-01", RobotCarSynthConfig(frames=4))  # ~3.7 MB of LIDAR scans
    assert str(info.value).startswith(str(root)) and list(root.iterdir()) == []


def test_image_reader_keeps_stored_pixels_and_warns_on_exif_orientation(tmp_path):
    """A rotated phone picture is read as stored (the sensor grid, as COLMAP) but never silently: a warning names it."""
    import warnings

    stored = np.random.default_rng(0).integers(0, 256, (6, 10, 3), dtype=np.uint8)
    for orientation in (2, 3, 6, 8):
        exif = Image.Exif()
        exif[0x0112] = orientation
        Image.fromarray(stored).save(tmp_path / f"o{orientation}.png", exif=exif)
        with pytest.warns(UserWarning, match=f"o{orientation}.png: EXIF orientation {orientation} ignored"):
            np.testing.assert_array_equal(read_color(tmp_path / f"o{orientation}.png"), stored)
    exif = Image.Exif()
    exif[0x0112] = 1
    Image.fromarray(stored).save(tmp_path / "upright.png", exif=exif)
    Image.fromarray(stored).save(tmp_path / "plain.png")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in ("upright.png", "plain.png"):
            np.testing.assert_array_equal(read_color(tmp_path / name), stored)


def test_write_folder_atomic_is_whole_or_nothing(tmp_path):
    """photoloc.data.files.write_folder_atomic (synth, the RobotCar synth and the map build use it): a failed
    write leaves the old folder and no partial one; a dead writer's partial folder is removed; success replaces."""
    from photoloc.data.files import partial_folder, write_folder_atomic

    target = tmp_path / "out"
    target.mkdir()
    (target / "old.txt").write_text("old")

    def failing(tmp):
        (tmp / "half.txt").write_text("half")
        raise RuntimeError("killed half-way")

    with pytest.raises(RuntimeError, match="half-way"):
        write_folder_atomic(target, failing, "the test folder")
    assert [p.name for p in tmp_path.iterdir()] == ["out"] and (target / "old.txt").read_text() == "old"
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    dead = tmp_path / f".out.partial-{socket.gethostname()}-{gone.pid}"
    dead.mkdir()
    alive = partial_folder(tmp_path, "other")  # another name's folder of a live process: left alone
    alive.mkdir()

    def ok(tmp):
        assert tmp == partial_folder(tmp_path, "out") and not any(tmp.iterdir())
        (tmp / "new.txt").write_text("new")

    assert write_folder_atomic(target, ok, "the test folder") == target
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["out", alive.name])
    assert [p.name for p in target.iterdir()] == ["new.txt"]

    def no_space(tmp):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp / "x"))

    with pytest.raises(DataError, match="no space left on the device for the test folder") as info:
        write_folder_atomic(target, no_space, "the test folder", needed=lambda tmp: 12345)
    assert "12.3 kB" in str(info.value) and str(info.value).startswith(str(tmp_path))
    assert [p.name for p in target.iterdir()] == ["new.txt"]


def _sigint_as_from_a_terminal() -> None:
    """In the child before exec: SIGINT at its default and unblocked, as a shell's foreground command has it. An
    ignored or blocked signal is inherited through exec, and under pytest-xdist (make test) the map build below
    twice ran to its end with exit 0 after the SIGINT, never in a serial run."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])


def test_sigint_during_map_build_leaves_the_old_map_and_no_partial(data, tmp_path, capsys, monkeypatch):
    """Ctrl-C half-way through `photoloc map build` over an existing map: a one-line message, exit 130, no
    traceback, no partial folder, and the previous map still opens with its own keyframes."""
    from photoloc.maploc import Map

    monkeypatch.setenv("PHOTOLOC_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "maps" / "room.map"
    assert main(["map", "build", "--data", str(data), "--scene", SCENE, "--out", str(out), "--every", "6"]) == 0
    capsys.readouterr()
    before = len(Map.open(out))
    child = subprocess.Popen([sys.executable, "-m", "photoloc.cli", "map", "build", "--data", str(data), "--scene",
                              SCENE, "--out", str(out), "--every", "1"],
                             env={**ENV, "PHOTOLOC_CACHE": str(tmp_path / "cache")}, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True,
                             preexec_fn=_sigint_as_from_a_terminal)
    try:
        deadline = time.monotonic() + 120
        # the partial folder exists from before the first keyframe on (its files only come at the end of a small
        # build, when the signal could land after the build's last check for it)
        while not list(out.parent.glob(".room.map.partial-*")):
            assert child.poll() is None, f"map build ended (rc {child.returncode}) before the signal"
            assert time.monotonic() < deadline, "map build wrote nothing within 120 s"
            time.sleep(0.01)
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=60)
    finally:
        child.kill()
    assert child.returncode == 130, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == "photoloc map: interrupted (SIGINT); no partial output was left", err
    assert sorted(p.name for p in out.parent.iterdir()) == ["room.map"]
    assert len(Map.open(out, verify=True)) == before


_TENSORBOARD_FULL = """
import sys
from pathlib import Path
from photoloc.errors import DataError
from photoloc.runfolder import RunLogs
logs = RunLogs(Path(sys.argv[1]), enabled=True)
try:
    for step in range(1, 20_000):
        logs.step({"epoch": 0, "step": step, **{f"loss{k}": 0.5 for k in range(12)}})
        if step % 50 == 0:
            logs.val({"epoch": 0, "step": step, "median_translation_m": 0.1})  # flushes
except DataError as exc:
    print(exc)
logs.close()
"""


def test_tensorboard_on_a_full_disk_is_one_clear_error(tmp_path):
    """RUN/tensorboard on its own 64 kB file system (log.csv keeps room): the writer thread's ENOSPC comes back
    as a DataError naming RUN/tensorboard with that file system's free space, and no raw thread traceback."""
    run = tmp_path / "run"
    with _tmpfs(run / "tensorboard", "64k"):
        done = _run(_TENSORBOARD_FULL, str(run))
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    assert done.stdout.startswith(f"{run / 'tensorboard'}: cannot write the TensorBoard events: no space left")
    assert "(0 B free;" in done.stdout, done.stdout
    rows = (run / "log.csv").read_text().splitlines()
    assert len(rows) >= 2 and rows[-1].startswith("0,")  # the CSV log is whole
