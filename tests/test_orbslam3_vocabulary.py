"""benchmarks/orbslam3_baseline.py's vocabulary in ORB-SLAM's DBoW2 text format (what its loader reads; ORB-SLAM3
itself is an optional GPL benchmark dependency and not needed here)."""

from __future__ import annotations

import numpy as np

from benchmarks.orbslam3_baseline import train_vocabulary
from photoloc.data.synth import SynthConfig, SyntheticScene


def test_the_vocabulary_is_a_breadth_first_tree_with_idf_leaf_weights(tmp_path):
    scene = SyntheticScene(SynthConfig(width=320, height=240), seed=0)
    poses = scene.trajectories()[0][::6][:4]
    images = [scene._trace(pose, None)[1] for pose in poses]
    path = train_vocabulary(images, tmp_path / "voc.txt", k=4, levels=3, per_image=300)
    text = path.read_text()
    assert not text.endswith("\n")  # ORB-SLAM's loader reads one node per line to the end of the file
    lines = text.split("\n")
    assert lines[0] == "4 3 0 0"  # k, levels, L1 scoring, TF-IDF weighting
    nodes = [line.split() for line in lines[1:]]
    assert all(len(n) == 35 for n in nodes)  # parent, is_leaf, 32 descriptor bytes, weight
    parents = [int(n[0]) for n in nodes]
    assert all(p < i for i, p in enumerate(parents, start=1))  # breadth-first: a parent before its children
    inner = set(parents)
    leaves = [n for i, n in enumerate(nodes, start=1) if n[1] == "1"]
    assert all(i not in inner for i, n in enumerate(nodes, start=1) if n[1] == "1")  # leaves have no children
    assert all(n[1] == "0" for i, n in enumerate(nodes, start=1) if i in inner)
    weights = np.array([float(n[-1]) for n in leaves])
    assert len(leaves) > 16 and np.all(weights >= 0) and np.all(weights <= np.log(4) + 1e-6) and weights.max() > 0
    assert all(0 <= int(b) <= 255 for n in nodes for b in n[2:34])
