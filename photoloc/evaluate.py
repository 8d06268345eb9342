"""Evaluation as the paper does it: per-frame pose errors, their medians, recall at thresholds, the
per-frame predictions as CSV, a trajectory plot per test sequence (ground truth vs prediction, as the
paper's Figure 2) and an error CDF.

Poses are camera-to-world, metres; quaternions w-first. Errors: translation ||x - x^||_2 (m) and rotation
2 acos(|<q, q^>|) (deg), from photoloc.geometry.
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from photoloc.data.files import is_disk_full, space_error, write_files_atomic
from photoloc.errors import DataError
from photoloc.geometry import rotation_error_deg, translation_error
from photoloc.poses import project_to_so3, quaternion_from_rotation, rotation_angle_deg

#: (metres, degrees) thresholds of the recall figures: the usual 7-Scenes bins, and 2 cm / 2 deg for map localizers.
RECALL_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.02, 2.0), (0.05, 5.0), (0.10, 10.0), (0.25, 10.0),
                                                      (0.50, 10.0))


@dataclass
class Predictions:
    """Predicted and ground-truth poses of N frames.

    positions, gt_positions: Nx3 metres; quaternions, gt_quaternions: Nx4 unit, w-first;
    sequences: N sequence names (e.g. "seq-02"); frames: N frame numbers within their sequence;
    columns: optional extra per-frame columns of predictions.csv, name -> N values (the map localizer's
    stage, confidence, inliers).
    timestamps: N seconds (the recording's time where the dataset has one, else None: the frame numbers).
    """

    positions: np.ndarray
    quaternions: np.ndarray
    gt_positions: np.ndarray
    gt_quaternions: np.ndarray
    sequences: list[str]
    frames: list[int]
    seconds: float = 0.0
    columns: dict[str, list] | None = None
    timestamps: np.ndarray | None = None

    @classmethod
    def from_poses(cls, poses: np.ndarray, gt: np.ndarray, sequences: list[str], frames: list[int],
                   **extra) -> "Predictions":
        """From Nx4x4 camera-to-world estimated and ground-truth poses (positions and w-first quaternions taken
        from them); extra: seconds, columns, timestamps."""
        return cls(poses[:, :3, 3], quaternion_from_rotation(poses[:, :3, :3]).reshape(-1, 4), gt[:, :3, 3],
                   quaternion_from_rotation(gt[:, :3, :3]).reshape(-1, 4), sequences, frames, **extra)

    def errors(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame (translation error m, rotation error deg), each of shape N."""
        t = translation_error(torch.from_numpy(self.positions), torch.from_numpy(self.gt_positions))
        r = rotation_error_deg(torch.from_numpy(self.quaternions), torch.from_numpy(self.gt_quaternions))
        return t.numpy().astype(np.float64), r.numpy().astype(np.float64)


def pose_metrics(translation_m: np.ndarray, rotation_deg: np.ndarray) -> dict:
    """Summary of per-frame errors: frames, medians, means and recall at RECALL_THRESHOLDS."""
    translation_m = np.asarray(translation_m, dtype=np.float64)
    rotation_deg = np.asarray(rotation_deg, dtype=np.float64)
    if translation_m.shape != rotation_deg.shape or translation_m.ndim != 1:
        raise ValueError(f"errors must be two 1-D arrays of one length, got {translation_m.shape} "
                         f"and {rotation_deg.shape}")
    if len(translation_m) == 0:
        raise ValueError("no frames to evaluate")
    recall = {
        f"{int(round(m * 100))}cm_{int(round(d))}deg": float(np.mean((translation_m <= m) & (rotation_deg <= d)))
        for m, d in RECALL_THRESHOLDS
    }
    return {
        "frames": int(len(translation_m)),
        "median_translation_m": float(np.median(translation_m)),
        "median_rotation_deg": float(np.median(rotation_deg)),
        "mean_translation_m": float(np.mean(translation_m)),
        "mean_rotation_deg": float(np.mean(rotation_deg)),
        "recall": recall,
    }


def _se3(poses: np.ndarray, what: str) -> np.ndarray:
    """Nx4x4 poses as evo accepts them: rotation projected onto SO(3), last row exactly (0, 0, 0, 1). DataError
    for a non-finite pose or a rotation part that is no rotation at all (det <= 0 or far from orthonormal)."""
    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    if not np.all(np.isfinite(poses)):
        bad = int(np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))[0])
        raise DataError(f"the {what} pose {bad} holds NaN or inf")
    R = poses[:, :3, :3]
    off = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2)) if len(R) else np.zeros(0)
    det = np.linalg.det(R) if len(R) else np.zeros(0)
    bad = np.flatnonzero((off > 1e-2) | (det <= 0))
    if len(bad):
        raise DataError(f"the {what} pose {int(bad[0])} has no rotation part (R^T R off I by {off[bad[0]]:.3g}, "
                        f"det {det[bad[0]]:.3g})")
    out = poses.copy()
    out[:, :3, :3] = project_to_so3(R)
    out[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return out


def trajectory_metrics(est_times: np.ndarray, est_poses: np.ndarray, ref_times: np.ndarray, ref_poses: np.ndarray,
                       max_diff_s: float = 0.02, align: bool = False, rpe_delta: float = 1.0,
                       rpe_unit: str = "frames", series: bool = False) -> dict:
    """APE and RPE of an estimated trajectory against a reference, computed by the `evo` package.

    est_times / ref_times: N / M float64 seconds; est_poses / ref_poses: Nx4x4 / Mx4x4 camera-to-world (metres),
    their rotations projected onto SO(3) first (photoloc.poses.project_to_so3: evo refuses rotations orthonormal
    only to ~1e-6).
    Poses are paired by nearest timestamp within `max_diff_s` (evo.core.sync.associate_trajectories, as
    `evo_ape --t_max_diff`). align=True first applies evo's SE(3) Umeyama alignment of the estimate to the
    reference (for odometry / SLAM; a relocalizer shares the reference's frame and is scored as is). RPE pairs
    poses `rpe_delta` apart in `rpe_unit` ("frames" or "m", evo's --delta / --delta_unit f|m), consecutive pairs.

    Returns {"pairs": matched poses, "max_diff_s", "aligned", "ape_translation_m", "ape_rotation_deg",
    "rpe_translation_m", "rpe_rotation_deg", "rpe_delta", "rpe_unit"}; each error entry is evo's statistics {rmse,
    mean, median, std, min, max} (None when too few poses for the RPE delta); with align also "alignment" (the 4x4
    applied to the estimate), "ape_rotation_deg_orientation_aligned" and "orientation_offset_deg"
    (_orientation_aligned: evo's rotation APE keeps what the positions' alignment leaves of the rotation).
    series=True adds "series": numpy arrays per matched pose (not JSON): timestamps, reference_xyz / estimate_xyz
    (Px3, the estimate aligned), ape_translation_m, ape_rotation_deg (P).
    DataError when no timestamps match, or with align fewer than 3 matched poses.
    """
    from evo.core import metrics as evo_metrics
    from evo.core import sync
    from evo.core.filters import FilterException
    from evo.core.trajectory import PoseTrajectory3D
    from evo.core.units import Unit

    units = {"frames": Unit.frames, "m": Unit.meters}
    if rpe_unit not in units:
        raise ValueError(f"rpe_unit must be 'frames' or 'm', got {rpe_unit!r}")
    # evo checks each pose is in SE(3) to 1e-6: recorded rotations are only that orthonormal (project_to_so3)
    ref = PoseTrajectory3D(poses_se3=list(_se3(ref_poses, "reference")), timestamps=np.asarray(ref_times),
                           name="reference")
    est = PoseTrajectory3D(poses_se3=list(_se3(est_poses, "estimated")), timestamps=np.asarray(est_times),
                           name="estimate")
    try:
        ref, est = sync.associate_trajectories(ref, est, max_diff=max_diff_s)
    except sync.SyncException as exc:
        raise DataError(f"no estimated pose within {max_diff_s} s of a reference pose ({exc})") from None
    out: dict = {"pairs": int(ref.num_poses), "max_diff_s": float(max_diff_s), "aligned": bool(align),
                 "rpe_delta": float(rpe_delta), "rpe_unit": rpe_unit}
    if align:
        if ref.num_poses < 3:
            raise DataError(f"{ref.num_poses} matched poses: an SE(3) alignment needs 3 or more")
        r_a, t_a, _ = est.align(ref, correct_scale=False)  # Umeyama, rotation + translation (metric depth: no scale)
        out["alignment"] = np.block([[np.asarray(r_a), np.asarray(t_a).reshape(3, 1)], [np.zeros((1, 3)), 1.0]]
                                    ).tolist()
    per_pose: dict = {}
    relations = {"translation_m": evo_metrics.PoseRelation.translation_part,
                 "rotation_deg": evo_metrics.PoseRelation.rotation_angle_deg}
    for name, relation in relations.items():
        ape = evo_metrics.APE(relation)
        ape.process_data((ref, est))
        out[f"ape_{name}"] = {k: float(v) for k, v in ape.get_all_statistics().items()}
        per_pose[f"ape_{name}"] = np.asarray(ape.error, np.float64)
        rpe = evo_metrics.RPE(relation, delta=rpe_delta, delta_unit=units[rpe_unit], all_pairs=False)
        try:
            rpe.process_data((ref, est))
            out[f"rpe_{name}"] = {k: float(v) for k, v in rpe.get_all_statistics().items()}
        except (FilterException, evo_metrics.MetricsException):  # fewer poses than the delta spans
            out[f"rpe_{name}"] = None
    if align:
        out.update(_orientation_aligned(np.asarray(ref.poses_se3), np.asarray(est.poses_se3)))
    if series:
        out["series"] = {"timestamps": np.asarray(ref.timestamps, np.float64),
                         "reference_xyz": np.asarray(ref.positions_xyz, np.float64),
                         "estimate_xyz": np.asarray(est.positions_xyz, np.float64), **per_pose}
    return out


def _orientation_aligned(ref: np.ndarray, est: np.ndarray) -> dict:
    """The rotation APE once the (position-aligned) estimate's orientations are also aligned: the world rotation
    delta = argmin sum ||R_ref - delta R_est||_F (SVD), then each angle(R_ref^T delta R_est) in degrees. Umeyama
    aligns positions only: a trajectory that turns on the spot (TUM fr1/rpy) leaves its rotation undetermined and
    evo's rotation APE then holds that offset (34 deg on the TUM sample for a 1.8 cm ATE) -> {"ape_rotation_deg_
    orientation_aligned": statistics, "orientation_offset_deg": angle of delta}."""
    R_ref, R_est = ref[:, :3, :3], est[:, :3, :3]
    delta = project_to_so3(np.einsum("nij,nkj->ik", R_ref, R_est))
    err = rotation_angle_deg(R_ref, delta @ R_est)
    stats = {"rmse": float(np.sqrt(np.mean(err ** 2))), "mean": float(err.mean()), "median": float(np.median(err)),
             "std": float(err.std()), "min": float(err.min()), "max": float(err.max())}
    return {"ape_rotation_deg_orientation_aligned": stats,
            "orientation_offset_deg": float(rotation_angle_deg(np.eye(3), delta))}


def record_timestamps(records: list) -> np.ndarray | None:
    """Seconds of each frame record: RecordingFrame.timestamp (s), RobotCarRecord.timestamp (us); None when the
    records carry no time (7-Scenes)."""
    if not records or not hasattr(records[0], "timestamp"):
        return None
    scale = 1e-6 if isinstance(records[0].timestamp, (int, np.integer)) else 1.0
    return np.array([float(r.timestamp) * scale for r in records], dtype=np.float64)


def trajectory_files(pred: Predictions, out_dir: Path) -> tuple[dict[Path, bytes], dict]:
    """Per sequence, the TUM-format trajectories OUT/trajectory_<seq>.estimate.txt and .groundtruth.txt (`evo_ape
    tum OUT/trajectory_S.groundtruth.txt OUT/trajectory_S.estimate.txt`) and their evo APE / RPE
    (trajectory_metrics, no alignment: a relocalizer shares the ground truth's frame). Timestamps are the
    recording's (s), else the frame numbers. Frames with a NaN/inf prediction are left out (counted).
    Returns ({path: bytes}, {seq: metrics})."""
    from photoloc.data.tum import trajectory_text

    files: dict[Path, bytes] = {}
    out: dict = {}
    seqs = np.array(pred.sequences)
    times = pred.timestamps if pred.timestamps is not None else np.asarray(pred.frames, dtype=np.float64)
    est = _poses(pred.positions, pred.quaternions)
    gt = _poses(pred.gt_positions, pred.gt_quaternions)
    finite = np.isfinite(est).all(axis=(1, 2))
    for seq in sorted(set(pred.sequences)):
        idx = np.flatnonzero(seqs == seq)
        idx = idx[np.argsort(times[idx], kind="stable")]
        good = idx[finite[idx]]
        stem = f"trajectory_{seq.replace('/', '_')}"
        note = f"photoloc eval, sequence {seq}; " + ("times: the recording's (s)" if pred.timestamps is not None
                                                    else "times: frame numbers (the dataset has no timestamps)")
        files[out_dir / f"{stem}.groundtruth.txt"] = trajectory_text(times[idx], gt[idx], note).encode()
        if len(good) == 0:
            out[seq] = {"pairs": 0, "left_out_nonfinite": int(len(idx))}
            continue
        files[out_dir / f"{stem}.estimate.txt"] = trajectory_text(times[good], est[good], note).encode()
        if len(np.unique(times[idx])) != len(idx):
            out[seq] = {"pairs": 0, "error": "repeated timestamps: no evo metrics"}
            continue
        gaps = np.diff(times[idx])
        m = trajectory_metrics(times[good], est[good], times[idx], gt[idx],
                               max_diff_s=float(min(0.02, 0.5 * gaps.min())) if len(gaps) else 0.02)
        m["left_out_nonfinite"] = int(len(idx) - len(good))
        out[seq] = m
    return files, out


def _poses(positions: np.ndarray, quaternions: np.ndarray) -> np.ndarray:
    """Nx3 positions and Nx4 w-first quaternions -> Nx4x4 camera-to-world (NaN where an input is not finite)."""
    from scipy.spatial.transform import Rotation

    n = len(positions)
    poses = np.full((n, 4, 4), np.nan)
    ok = np.isfinite(positions).all(axis=1) & np.isfinite(quaternions).all(axis=1)
    ok &= np.linalg.norm(np.nan_to_num(quaternions), axis=1) > 1e-12
    poses[ok] = np.eye(4)
    if np.any(ok):
        poses[ok, :3, :3] = Rotation.from_quat(quaternions[ok], scalar_first=True).as_matrix()
        poses[ok, :3, 3] = positions[ok]
    return poses


def format_trajectory_metrics(m: dict) -> str:
    """One line: APE and RPE RMSE (translation cm, rotation deg) and the pairs they count."""
    def part(key: str, scale: float, unit: str) -> str:
        return "-" if m.get(key) is None else f"{scale * m[key]['rmse']:.2f} {unit}"

    offset = m.get("orientation_offset_deg")
    turned = (f" ({part('ape_rotation_deg_orientation_aligned', 1, 'deg')} with the orientations aligned too: the "
              f"positions' alignment leaves them {offset:.1f} deg off)" if offset is not None and offset > 1.0 else "")
    return (f"evo APE rmse {part('ape_translation_m', 100, 'cm')} / {part('ape_rotation_deg', 1, 'deg')}{turned}, "
            f"RPE rmse (delta {m['rpe_delta']:g} {m['rpe_unit']}) {part('rpe_translation_m', 100, 'cm')} / "
            f"{part('rpe_rotation_deg', 1, 'deg')}, {m['pairs']} poses" + (", SE(3)-aligned" if m["aligned"] else ""))


@torch.no_grad()
def predict(localize, dataset, sequences: list[str], frames: list[int], batch_size: int = 16) -> Predictions:
    """Run `localize(images Bx3xHxW in [0, 1]) -> (positions Bx3, unit quaternions Bx4)` over a
    photoloc.data.pairs.FrameDataset (keys image, position, quaternion)."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    out_p, out_q, gt_p, gt_q = [], [], [], []
    start = time.perf_counter()
    for batch in loader:
        p, q = localize(batch["image"])
        out_p.append(torch.as_tensor(p, dtype=torch.float64))
        out_q.append(torch.as_tensor(q, dtype=torch.float64))
        gt_p.append(batch["position"].double())
        gt_q.append(batch["quaternion"].double())
    seconds = time.perf_counter() - start
    return Predictions(
        positions=torch.cat(out_p).numpy(),
        quaternions=torch.cat(out_q).numpy(),
        gt_positions=torch.cat(gt_p).numpy(),
        gt_quaternions=torch.cat(gt_q).numpy(),
        sequences=list(sequences),
        frames=list(frames),
        seconds=seconds,
    )


def predictions_csv(pred: Predictions) -> str:
    """The predictions.csv text: one row per frame: sequence, frame, predicted and true position/quaternion,
    both errors."""
    t_err, r_err = pred.errors()
    extra = pred.columns or {}
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(["sequence", "frame", "x", "y", "z", "qw", "qx", "qy", "qz",
                "gt_x", "gt_y", "gt_z", "gt_qw", "gt_qx", "gt_qy", "gt_qz",
                "translation_error_m", "rotation_error_deg", *extra])
    for i in range(len(t_err)):
        w.writerow([pred.sequences[i], pred.frames[i],
                    *(f"{v:.6f}" for v in pred.positions[i]), *(f"{v:.6f}" for v in pred.quaternions[i]),
                    *(f"{v:.6f}" for v in pred.gt_positions[i]), *(f"{v:.6f}" for v in pred.gt_quaternions[i]),
                    f"{t_err[i]:.6f}", f"{r_err[i]:.4f}", *(values[i] for values in extra.values())])
    return buf.getvalue()


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def render_trajectories(pred: Predictions, title: str = "") -> dict[str, bytes]:
    """One PNG per sequence, {"trajectory_<seq>.png": bytes}: 3D ground truth (green) vs prediction (red), as
    the paper's Figure 2."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = {}
    seqs = np.array(pred.sequences)
    t_err, r_err = pred.errors()
    for seq in sorted(set(pred.sequences)):
        idx = np.flatnonzero(seqs == seq)
        idx = idx[np.argsort(np.array(pred.frames)[idx])]
        gt, pr = pred.gt_positions[idx], pred.positions[idx]
        fig = plt.figure(figsize=(6, 5))
        ax = fig.add_subplot(projection="3d")
        ax.plot(gt[:, 0], gt[:, 1], gt[:, 2], color="green", lw=1.5, label="ground truth")
        ax.plot(pr[:, 0], pr[:, 1], pr[:, 2], color="red", lw=1.0, label="prediction")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.set_title(f"{title} {seq}: median {np.median(t_err[idx]):.3f} m, {np.median(r_err[idx]):.2f} deg".strip())
        ax.legend(loc="upper left")
        out[f"trajectory_{seq}.png"] = _png(fig)
    return out


def render_error_cdf(pred: Predictions, title: str = "") -> bytes:
    """PNG bytes of the cumulative distribution of the translation and rotation errors, side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_err, r_err = pred.errors()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, err, unit in ((axes[0], t_err, "translation error (m)"), (axes[1], r_err, "rotation error (deg)")):
        srt = np.sort(err)
        ax.plot(srt, np.arange(1, len(srt) + 1) / len(srt))
        ax.set_xlabel(unit)
        ax.set_ylabel("fraction of frames")
        ax.grid(alpha=0.3)
        ax.axvline(np.median(err), color="gray", ls="--", lw=0.8)
    fig.suptitle(title or "error CDF")
    return _png(fig)


def prepare_report_dir(out_dir: str | os.PathLike) -> Path:
    """Create the report folder and check it is writable -> DataError naming it (called before an evaluation
    runs, so an unwritable --out is found before the queries, not after)."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        if is_disk_full(exc):
            raise space_error(out_dir, None, "the evaluation report") from None
        raise DataError(f"cannot create the evaluation folder ({exc.strerror or exc})", exc.filename or out_dir) \
            from None
    if not out_dir.is_dir() or not os.access(out_dir, os.W_OK | os.X_OK):
        raise DataError("the evaluation folder is not a writable folder", out_dir)
    return out_dir


def write_report(pred: Predictions, out_dir: Path, title: str = "", extra: dict | None = None) -> dict:
    """Write metrics.json, predictions.csv, trajectory_<seq>.png per sequence and error_cdf.png into
    out_dir; return the metrics dict (with a per-sequence breakdown).

    Everything is rendered in memory first, then written together (write_files_atomic: free space checked
    with the exact size, temporary files renamed into place), so a full or unwritable disk leaves the
    previous report as it was and raises a DataError naming the folder and the bytes needed."""
    out_dir = prepare_report_dir(out_dir)
    t_err, r_err = pred.errors()
    metrics = pose_metrics(t_err, r_err)
    seqs = np.array(pred.sequences)
    metrics["per_sequence"] = {s: pose_metrics(t_err[seqs == s], r_err[seqs == s]) for s in sorted(set(pred.sequences))}
    metrics["inference_seconds"] = pred.seconds
    # frames whose predicted pose has NaN/inf (a diverged model): counted as misses by the recalls, and
    # `photoloc eval` exits non-zero when there are any
    metrics["nonfinite_predictions"] = int(np.count_nonzero(
        ~(np.isfinite(pred.positions).all(axis=1) & np.isfinite(pred.quaternions).all(axis=1))))
    if extra:
        metrics.update(extra)
    files = {out_dir / "predictions.csv": predictions_csv(pred).encode()}
    tum_files, metrics["trajectory"] = trajectory_files(pred, out_dir)  # TUM-format trajectories + evo APE/RPE
    files.update(tum_files)
    plots = render_trajectories(pred, title)
    plots["error_cdf.png"] = render_error_cdf(pred, title)
    files.update({out_dir / name: data for name, data in plots.items()})
    metrics["plots"] = list(plots)
    files[out_dir / "metrics.json"] = json.dumps(metrics, indent=2).encode()
    write_files_atomic(files, f"the evaluation report in {out_dir.name}")
    return metrics


def format_table(metrics: dict) -> str:
    """A small Markdown table of the metrics (overall and per sequence)."""
    rows = [("all", metrics)] + list(metrics.get("per_sequence", {}).items())
    keys = [f"{int(round(m * 100))}cm_{int(round(d))}deg" for m, d in RECALL_THRESHOLDS]
    lines = ["| split | frames | median m | median deg | mean m | mean deg | " + " | ".join(keys) + " |",
             "|---" * (6 + len(keys)) + "|"]
    for name, m in rows:
        rec = " | ".join(f"{100 * m['recall'][k]:.1f}%" for k in keys)
        lines.append(f"| {name} | {m['frames']} | {m['median_translation_m']:.3f} | {m['median_rotation_deg']:.2f} | "
                     f"{m['mean_translation_m']:.3f} | {m['mean_rotation_deg']:.2f} | {rec} |")
    return "\n".join(lines)



def checkpoint_store(ckpt, split: str, root: str | None = None, scene: str | None = None):
    """The FrameStore of `split` prepared as the photoloc.checkpoint.Checkpoint `ckpt` was trained (its data
    settings: resolution, registration, cache); root/scene default to the checkpoint's."""
    from dataclasses import replace

    from photoloc.errors import ConfigError

    data = replace(ckpt.data, root=root or ckpt.data.root, scene=scene or ckpt.data.scene)
    if not data.root or not (data.scene or data.dataset != "7scenes"):
        raise ConfigError(f"{ckpt.path or 'checkpoint'}: the checkpoint does not name its data; "
                          f"pass --data ROOT --scene NAME")
    return data.open_store(split, progress=True)


def spread_images(store, count: int = 32) -> list[np.ndarray]:
    """`count` colour images (HxWx3 uint8) spread evenly over a store: int8 calibration / engine checks."""
    step = max(1, len(store) // count)
    return [store.image(i) for i in range(0, len(store), step)][:count]


def evaluate_checkpoint(checkpoint: str | Path, out_dir: str | Path, root: str | None = None,
                        scene: str | None = None, split: str = "test", engine: str = "eager",
                        batch_size: int = 16, calibration_frames: int = 32) -> dict:
    """`photoloc eval`: predict every frame of ROOT/scene's `split` with a training checkpoint and write
    the report (see write_report). Data root, scene and preprocessing default to the checkpoint's config;
    `engine` is one of photoloc.export.ENGINES (int8 and "auto" calibrate on training frames)."""
    from photoloc.checkpoint import Checkpoint
    from photoloc.data.pairs import FrameDataset
    from photoloc.export import Localizer

    ckpt = Checkpoint.read(checkpoint)
    store = checkpoint_store(ckpt, split, root, scene)
    calibration = None
    if engine in ("auto", "onnx-int8"):
        calibration = spread_images(checkpoint_store(ckpt, "train", root, scene), calibration_frames)
    localizer = Localizer(ckpt.build_model(), engine=engine, height=store.settings.height,
                          width=store.settings.width, calibration_images=calibration)
    records = store.records
    pred = predict(localizer, FrameDataset(store), [r.sequence for r in records], [r.frame for r in records],
                   batch_size=batch_size)
    pred.timestamps = record_timestamps(records)
    scene_name = records[0].scene
    return write_report(pred, Path(out_dir), title=f"{scene_name} {split}",
                        extra={"checkpoint": str(checkpoint), "split": split, "scene": scene_name,
                               "engine": localizer.engine})
