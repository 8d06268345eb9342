"""Evaluation as the paper does it: per-frame pose errors, their medians, recall at thresholds, the
per-frame predictions as CSV, a trajectory plot per test sequence (ground truth vs prediction, as the
paper's Figure 2) and an error CDF.

Poses are camera-to-world, metres; quaternions w-first. Errors: translation ||x - x^||_2 (m) and rotation
2 acos(|<q, q^>|) (deg), from photoloc.geometry.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from photoloc.geometry import rotation_error_deg, translation_error

#: (metres, degrees) thresholds of the recall figures: the usual 7-Scenes bins.
RECALL_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.05, 5.0), (0.10, 10.0), (0.25, 10.0), (0.50, 10.0))


@dataclass
class Predictions:
    """Predicted and ground-truth poses of N frames.

    positions, gt_positions: Nx3 metres; quaternions, gt_quaternions: Nx4 unit, w-first;
    sequences: N sequence names (e.g. "seq-02"); frames: N frame numbers within their sequence.
    """

    positions: np.ndarray
    quaternions: np.ndarray
    gt_positions: np.ndarray
    gt_quaternions: np.ndarray
    sequences: list[str]
    frames: list[int]
    seconds: float = 0.0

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


def write_predictions_csv(pred: Predictions, path: Path) -> None:
    """One row per frame: sequence, frame, predicted and true position/quaternion, both errors."""
    t_err, r_err = pred.errors()
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["sequence", "frame", "x", "y", "z", "qw", "qx", "qy", "qz",
                    "gt_x", "gt_y", "gt_z", "gt_qw", "gt_qx", "gt_qy", "gt_qz",
                    "translation_error_m", "rotation_error_deg"])
        for i in range(len(t_err)):
            w.writerow([pred.sequences[i], pred.frames[i],
                        *(f"{v:.6f}" for v in pred.positions[i]), *(f"{v:.6f}" for v in pred.quaternions[i]),
                        *(f"{v:.6f}" for v in pred.gt_positions[i]), *(f"{v:.6f}" for v in pred.gt_quaternions[i]),
                        f"{t_err[i]:.6f}", f"{r_err[i]:.4f}"])


def plot_trajectories(pred: Predictions, out_dir: Path, title: str = "") -> list[Path]:
    """One PNG per sequence: 3D ground truth (green) vs prediction (red), as the paper's Figure 2."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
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
        path = out_dir / f"trajectory_{seq}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        paths.append(path)
    return paths


def plot_error_cdf(pred: Predictions, path: Path, title: str = "") -> Path:
    """Cumulative distribution of the translation and rotation errors, side by side."""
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
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def write_report(pred: Predictions, out_dir: Path, title: str = "", extra: dict | None = None) -> dict:
    """Write metrics.json, predictions.csv, trajectory_<seq>.png per sequence and error_cdf.png into
    out_dir; return the metrics dict (with a per-sequence breakdown)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_err, r_err = pred.errors()
    metrics = pose_metrics(t_err, r_err)
    seqs = np.array(pred.sequences)
    metrics["per_sequence"] = {s: pose_metrics(t_err[seqs == s], r_err[seqs == s]) for s in sorted(set(pred.sequences))}
    metrics["inference_seconds"] = pred.seconds
    if extra:
        metrics.update(extra)
    write_predictions_csv(pred, out_dir / "predictions.csv")
    metrics["plots"] = [p.name for p in plot_trajectories(pred, out_dir, title)]
    metrics["plots"].append(plot_error_cdf(pred, out_dir / "error_cdf.png", title).name)
    with open(out_dir / "metrics.json", "w") as f:
        json.dump(metrics, f, indent=2)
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




def checkpoint_store(ckpt: dict, split: str, root: str | None = None, scene: str | None = None,
                     source: object = "checkpoint"):
    """The FrameStore of `split` prepared as the checkpoint was trained (its config's data section:
    resolution, registration, cache); root/scene default to the checkpoint's."""
    from photoloc.data.cache import FrameStore
    from photoloc.data.sevenscenes import FrameSettings
    from photoloc.errors import ConfigError

    data = dict((ckpt.get("config") or {}).get("data") or {})
    if data.get("dataset") == "robotcar":  # photoloc.data.robotcar: "train" / "test" are its traversal lists
        from photoloc.data.robotcar import open_from_config

        return open_from_config(data, split, root=root)
    root = root or data.get("root")
    scene = scene or data.get("scene")
    if not root or not scene:
        raise ConfigError(f"{source}: the checkpoint does not name its data; pass --data ROOT --scene NAME")
    input_size = (ckpt.get("model_config") or {}).get("input_size") or (240, 320)
    settings = FrameSettings(width=int(data.get("width", input_size[1])), height=int(data.get("height", input_size[0])),
                             register_depth=bool(data.get("register_depth", True)))
    return FrameStore.open(root, scene, split, settings, cache_dir=data.get("cache_dir"),
                           use_cache=bool(data.get("use_cache", True)))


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
    from photoloc.data.pairs import FrameDataset
    from photoloc.export import Localizer
    from photoloc.models import load_model, read_checkpoint

    ckpt = read_checkpoint(checkpoint)
    store = checkpoint_store(ckpt, split, root, scene, checkpoint)
    calibration = None
    if engine in ("auto", "onnx-int8"):
        calibration = spread_images(checkpoint_store(ckpt, "train", root, scene, checkpoint), calibration_frames)
    localizer = Localizer(load_model(checkpoint), engine=engine, height=store.settings.height,
                          width=store.settings.width, calibration_images=calibration)
    records = store.records
    pred = predict(localizer, FrameDataset(store), [r.sequence for r in records], [r.frame for r in records],
                   batch_size=batch_size)
    scene_name = records[0].scene
    return write_report(pred, Path(out_dir), title=f"{scene_name} {split}",
                        extra={"checkpoint": str(checkpoint), "split": split, "scene": scene_name,
                               "engine": localizer.engine})
