"""`photoloc eval --trajectory EST.txt --reference GT.txt`: an estimated trajectory (a SLAM / mapping run, `photoloc
track --trajectory`, `photoloc map build --poses estimate`'s MAP/trajectory.txt) scored against any reference, both
TUM trajectory files (`timestamp tx ty tz qx qy qz qw`, camera-to-world, metres; photoloc.data.tum.read_trajectory:
a bad line is a DataError naming the file and the line).

    metrics = evaluate_trajectory_files("EST.txt", "GT.txt", "OUT")   # OUT/metrics.json, OUT/trajectory.png

The metrics are evo's (photoloc.evaluate.trajectory_metrics, the one place that calls evo): poses paired by nearest
timestamp within max_diff_s, the estimate SE(3)-aligned to the reference (Umeyama, rotation + translation, no scale:
RGB-D depth is metric; align=False scores it in the reference's frame as is, for a relocalizer), APE (the ATE of
the RGB-D SLAM literature: its translation RMSE) and RPE over rpe_delta frames (or metres). The plot: the two
trajectories from above (the two axes of the reference's widest spread) and the APE over time.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from photoloc.data.files import write_files_atomic
from photoloc.errors import DataError

__all__ = ["evaluate_trajectory_files", "render_trajectory_plot"]

_AXES = "xyz"


def _top_down_axes(xyz: np.ndarray) -> tuple[int, int]:
    """The two world axes along which the reference spreads most (a floor plan for a hand-held or wheeled camera
    whichever axis is up: TUM's mocap z, a first-camera frame's y)."""
    spread = np.ptp(xyz, axis=0) if len(xyz) else np.ones(3)
    a, b = sorted(np.argsort(spread)[-2:])
    return int(a), int(b)


def render_trajectory_plot(series: dict, title: str = "") -> bytes:
    """PNG bytes: left, the reference (green) and the aligned estimate (red) from above, each pair joined by a grey
    line; right, the APE translation (cm) and rotation (deg) against time (s from the first matched pose)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref, est = series["reference_xyz"], series["estimate_xyz"]
    a, b = _top_down_axes(ref)
    t = series["timestamps"] - series["timestamps"][0]
    fig, (ax, ax_t) = plt.subplots(1, 2, figsize=(11, 4.5), gridspec_kw={"width_ratios": [1, 1.3]})
    for r, e in zip(ref[:: max(1, len(ref) // 200)], est[:: max(1, len(est) // 200)]):
        ax.plot([r[a], e[a]], [r[b], e[b]], color="0.8", lw=0.5, zorder=1)
    ax.plot(ref[:, a], ref[:, b], color="green", lw=1.5, label="reference", zorder=2)
    ax.plot(est[:, a], est[:, b], color="red", lw=1.0, label="estimate", zorder=3)
    ax.plot(ref[0, a], ref[0, b], "ko", ms=4, label="start")
    ax.set_xlabel(f"{_AXES[a]} (m)")
    ax.set_ylabel(f"{_AXES[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("from above")
    ax_t.plot(t, 100 * series["ape_translation_m"], color="tab:blue", lw=1.0)
    ax_t.set_xlabel("time (s)")
    ax_t.set_ylabel("APE translation (cm)", color="tab:blue")
    ax_t.grid(alpha=0.3)
    ax_r = ax_t.twinx()
    ax_r.plot(t, series["ape_rotation_deg"], color="tab:orange", lw=0.8)
    ax_r.set_ylabel("APE rotation (deg)", color="tab:orange")
    ax_t.set_title("error over time")
    fig.suptitle(title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def evaluate_trajectory_files(estimate: str | os.PathLike, reference: str | os.PathLike,
                              out_dir: str | os.PathLike | None = None, max_diff_s: float = 0.02, align: bool = True,
                              rpe_delta: float = 1.0, rpe_unit: str = "frames") -> dict:
    """Score the TUM trajectory `estimate` against `reference` (module docstring) and, with out_dir, write
    OUT/metrics.json and OUT/trajectory.png (together, atomically). Returns the metrics: trajectory_metrics' dict
    plus "estimate", "reference" (paths), "estimate_poses", "reference_poses" (counts) and "files".

    DataError naming the file: absent, a bad line (with its number), no pose; naming both: no pose of one within
    max_diff_s of the other (their time spans given), fewer than 3 matched poses to align."""
    from photoloc.data.tum import read_trajectory
    from photoloc.evaluate import prepare_report_dir, trajectory_metrics

    if not (np.isfinite(max_diff_s) and max_diff_s > 0):
        raise DataError(f"--max-diff {max_diff_s!r}: must be a positive number of seconds")
    est_path, ref_path = Path(estimate), Path(reference)
    est_t, est_poses = read_trajectory(est_path)
    ref_t, ref_poses = read_trajectory(ref_path)
    try:
        metrics = trajectory_metrics(est_t, est_poses, ref_t, ref_poses, max_diff_s=max_diff_s, align=align,
                                     rpe_delta=rpe_delta, rpe_unit=rpe_unit, series=True)
    except DataError as exc:
        raise DataError(f"{est_path} against {ref_path}: {exc.args[0] if exc.args else exc} (estimate "
                        f"{est_t[0]:.3f}-{est_t[-1]:.3f} s, {len(est_t)} poses; reference {ref_t[0]:.3f}-"
                        f"{ref_t[-1]:.3f} s, {len(ref_t)} poses; --max-diff {max_diff_s:g} s)") from None
    series = metrics.pop("series")
    metrics.update({"estimate": str(est_path.absolute()), "reference": str(ref_path.absolute()),
                    "estimate_poses": int(len(est_t)), "reference_poses": int(len(ref_t)),
                    "alignment_kind": "SE(3) Umeyama, no scale" if align else "none",
                    "files": []})
    if out_dir is not None:
        out = prepare_report_dir(out_dir)
        metrics["files"] = ["metrics.json", "trajectory.png"]
        title = (f"{est_path.name} vs {ref_path.name}: APE rmse {100 * metrics['ape_translation_m']['rmse']:.2f} cm"
                 + (" (SE(3)-aligned)" if align else ""))
        write_files_atomic({out / "metrics.json": json.dumps(metrics, indent=2).encode(),
                            out / "trajectory.png": render_trajectory_plot(series, title)},
                           f"the trajectory evaluation in {out.name}")
    return metrics
