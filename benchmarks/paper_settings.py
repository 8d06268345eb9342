"""The paper-reproduction suite's settings: the one place to size its budget (benchmarks/paper_suite.py runs it).

Every trained run is PRESET <- COMMON <- network <- loss <- cell extras <- --set overrides <- runtime.seed.
Also: the paper's numbers, the comparisons the report makes, and the report's titles.
"""

from __future__ import annotations

from photoloc.data.synth import SynthConfig

PRESET = "cpu"  #: "ours" = this preset's backbone, resolution, optimiser (read from photoloc.train.PRESETS)
SEEDS = 3  #: seeds per trained cell (--seeds)
EPOCHS = {"real": 7, "outdoor": 7}  #: epochs of every trained run per data set (--epochs overrides both)
COMMON = ["runtime.progress=false", "runtime.log_every_steps=5", "runtime.val_every=0",
          # the reproduction as measured (docs/results.md): without the cpu preset's novel views and augmentation
          # of issue 10, so that its cells keep their run keys and stay the paper's recipe on the cpu backbone
          "data.views_share=0", "data.color_jitter=0", "data.jitter_hue=0", "data.crop_scale=1"]
CURVES = ["runtime.val_every=1"]  #: validate after every epoch: the convergence curves (val.csv)
NETWORKS = {
    "ours": [],  # the preset's backbone (efficientnet_lite0 ImageNet at the time of writing)
    "posenet": ["model.backbone=googlenet", "model.pretrained={googlenet}"],  # {googlenet}: imagenet | none
}
LOSSES = {
    "L_D": ["loss.lambda_p=0", "loss.lambda_s=0"],
    "full": [],  # L_D + L_P + L_S with the preset's lambdas (the paper's 1, 0.01, 0.1 unless the preset says)
    # PoseNet with learned weighting (Kendall & Cipolla 2017): s_x = 0, s_q = -3 as Kendall et al. start
    "learned_beta": ["loss.lambda_p=0", "loss.lambda_s=0", "loss.learn_beta=true", "loss.s_x_init=0.0",
                     "loss.s_q_init=-3.0"],
}
#: cell id -> table, data set, network, loss, extra overrides. Cells with equal resolved configs share runs.
CELLS: dict[str, dict] = {
    "t2_posenet_LD": dict(table="table2", data="real", network="posenet", loss="L_D", extra=[]),
    "t2_posenet_full": dict(table="table2", data="real", network="posenet", loss="full", extra=[]),
    "t2_ours_LD": dict(table="table2", data="real", network="ours", loss="L_D", extra=CURVES),
    "t2_ours_full": dict(table="table2", data="real", network="ours", loss="full", extra=CURVES),
    "t3_depth20": dict(table="table3", data="real", network="ours", loss="full", extra=["data.depth_fraction=0.2"]),
    "t3_depth60": dict(table="table3", data="real", network="ours", loss="full", extra=["data.depth_fraction=0.6"]),
    "t3_depth100": dict(table="table3", data="real", network="ours", loss="full", extra=CURVES),  # = t2_ours_full
    "t4_gt_current": dict(table="table4", data="real", network="ours", loss="full",
                          extra=["loss.strategy=gt_current"]),
    "t4_self_supervised": dict(table="table4", data="real", network="ours", loss="full", extra=CURVES),  # = t2
    "t5_posenet_LD": dict(table="table5", data="outdoor", network="posenet", loss="L_D", extra=[]),
    "t5_ours_LD": dict(table="table5", data="outdoor", network="ours", loss="L_D", extra=[]),
    "t5_ours_full": dict(table="table5", data="outdoor", network="ours", loss="full", extra=[]),
    "ref_posenet_learned_beta": dict(table="reference", data="real", network="posenet", loss="learned_beta",
                                     extra=[]),
}
#: The data sets. "real": the 7-Scenes sample; "outdoor": a synthetic street loop (sparse LIDAR depth,
#: < 5 % of the pixels, < 20 m; a lighting change per sequence, as RobotCar's train/test days differ).
#: Synthetic scenes are rendered AT THE TRAINING RESOLUTION (width/height here are replaced by the runs'
#: data.width/height): resizing sparse depth min-pools it onto more pixels (320x240 -> 224x168 turned 3.2 %
#: of the pixels into 6.6 %), rendering at 224x168 keeps ~3.4 %.
OUTDOOR_SYNTH = SynthConfig(width=320, height=240, sequences=4, frames=200, outdoor=True, lighting_change=True)
SYNTH_SEED = 0
#: --quick: toy synthetic scenes for both data sets (rendered at the quick training size), 2 seeds, 1 epoch,
#: tiny images, one step per epoch.
QUICK_SYNTH = {
    "real": SynthConfig(width=96, height=72, sequences=3, frames=6),
    "outdoor": SynthConfig(width=96, height=72, sequences=3, frames=6, outdoor=True, lighting_change=True),
}
QUICK = {"seeds": 2, "epochs": 1, "overrides": ["data.width=64", "data.height=48", "optim.batch_pairs=8"]}
#: The reference rows that need no training (photoloc.baselines), on every data set used.
REFERENCE_BASELINES = ("mean_pose", "nearest_position_oracle", "retrieval")
#: Cells whose representative seed's eval/trajectory_*.png are copied next to the report.
TRAJECTORY_CELLS = ("t2_posenet_LD", "t2_ours_LD", "t2_ours_full", "t5_posenet_LD", "t5_ours_full")
#: The convergence plot: (label, cell) curves from val.csv (cells must carry CURVES).
CONVERGENCE = (("L_D", "t2_ours_LD"), ("L_D + L_P + L_S", "t2_ours_full"))

# The paper's numbers (median translation m, rotation deg): the 7-Scenes RedKitchen row of Tables 2-4 and
# the RobotCar row of Table 5 (test subset 2014-05-14-13-53-47).
PAPER = {
    "t2_posenet_LD": (0.59, 8.64), "t2_posenet_full": (0.24, 7.19), "t2_ours_LD": (0.23, 8.53),
    "t2_ours_full": (0.21, 6.71),
    "t3_depth20": (0.23, 10.76), "t3_depth60": (0.22, 10.18), "t3_depth100": (0.21, 6.71),
    "t4_gt_current": (0.23, 7.53), "t4_self_supervised": (0.21, 6.71),
    "t5_posenet_LD": (25.59, 15.96), "t5_ours_LD": (22.09, 10.60), "t5_ours_full": (16.28, 7.17),
}
PAPER_SOURCE = {"real": "paper: full 7-Scenes RedKitchen",
                "outdoor": "paper: Oxford RobotCar LOOP, 2014-05-14-13-53-47"}
#: (table, a, b): "is a better than b" comparisons reported with the no-difference rule. "ref:<data>:<name>"
#: names a reference row.
COMPARISONS = (
    ("table2", "t2_posenet_full", "t2_posenet_LD"),
    ("table2", "t2_ours_full", "t2_ours_LD"),
    ("table2", "t2_ours_LD", "t2_posenet_LD"),
    ("table2", "t2_ours_full", "t2_posenet_full"),
    ("table3", "t3_depth20", "t3_depth100"),
    ("table3", "t3_depth60", "t3_depth100"),
    ("table3", "t3_depth20", "t3_depth60"),
    ("table4", "t4_self_supervised", "t4_gt_current"),
    ("table5", "t5_ours_LD", "t5_posenet_LD"),
    ("table5", "t5_ours_full", "t5_posenet_LD"),
    ("table5", "t5_ours_full", "t5_ours_LD"),
    ("reference", "t2_ours_full", "ref:real:retrieval"),
    ("reference", "t2_ours_LD", "ref:real:retrieval"),
    ("reference", "t5_ours_full", "ref:outdoor:retrieval"),
    ("reference", "ref_posenet_learned_beta", "t2_posenet_LD"),
)
METRICS = ("median_translation_m", "median_rotation_deg")
TABLE_TITLES = {
    "table2": "Table 2: network x loss",
    "table3": "Table 3: depth fraction (ours, L_D + L_P + L_S)",
    "table4": "Table 4: self-supervised (both poses predicted) vs ground-truth pose of I_t",
    "table5": "Table 5 analogue: outdoor, sparse LIDAR-like depth",
    "reference": "Reference rows",
}
CELL_TITLES = {
    "t2_posenet_LD": "PoseNet (GoogLeNet), L_D", "t2_posenet_full": "PoseNet (GoogLeNet), L_D + L_P + L_S",
    "t2_ours_LD": "Ours, L_D", "t2_ours_full": "Ours, L_D + L_P + L_S",
    "t3_depth20": "20 % depth", "t3_depth60": "60 % depth", "t3_depth100": "100 % depth",
    "t4_gt_current": "w/o self-supervision (GT pose of I_t)", "t4_self_supervised": "w/ self-supervision",
    "t5_posenet_LD": "PoseNet (GoogLeNet), L_D", "t5_ours_LD": "Ours, L_D", "t5_ours_full": "Ours, L_D + L_P + L_S",
    "ref_posenet_learned_beta": "PoseNet (GoogLeNet), learned beta (Kendall 2017), L_D",
}
REFERENCE_TITLES = {"mean_pose": "mean training pose", "nearest_position_oracle": "ORACLE: nearest training position",
                    "retrieval": "image retrieval (ImageNet EfficientNet-Lite0 features)"}
CONCLUSION_BEGIN = "<!-- BEGIN CONCLUSION: hand-written; the generator keeps this section exactly as it is -->"
CONCLUSION_END = "<!-- END CONCLUSION -->"
CONCLUSION_PLACEHOLDER = ("_Placeholder: the lead writes the conclusion here after the real run (where the "
                          "constraint helps, where it does not, by how much, and why; whether ours beats "
                          "retrieval). The generator never overwrites this section._")
