"""The README's Python API example runs as written (on a tiny synthetic scene, with a tiny training budget)."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from photoloc.data.synth import SynthConfig, write_scene

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_python_example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert len(blocks) == 1, "README.md should hold exactly one Python example"
    return blocks[0]


def substitute(code: str, old: str, new: str) -> str:
    assert old in code, f"README example no longer contains {old!r}: update this test with it"
    return code.replace(old, new)


@pytest.mark.slow
def test_readme_python_example_runs(tmp_path, monkeypatch):
    root = tmp_path / "data"
    write_scene(root, "room", SynthConfig(width=128, height=96, sequences=3, frames=16), seed=0)
    monkeypatch.setenv("PHOTOLOC_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    code = readme_python_example()
    code = substitute(code, 'ROOT, SCENE = "data", "room"', f'ROOT, SCENE = {str(root)!r}, "room"')
    # the example's training, made tiny: 64x48, one epoch, no validation
    code = substitute(code, 'f"data.scene={SCENE}"]',
                      'f"data.scene={SCENE}", "data.width=64", "data.height=48", "optim.epochs=1", '
                      '"optim.batch_pairs=4", "runtime.val_every=0"]')
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    positions, quaternions = namespace["positions"], namespace["quaternions"]
    assert len(namespace["images"]) == 4 and namespace["frame"].state in ("tracking", "relocalized", "lost")
    assert positions.shape == (4, 3) and quaternions.shape == (4, 4)
    assert (tmp_path / "runs" / "r1" / "checkpoints" / "final.pt").is_file()
    mapped = namespace["mapped"]  # the Mapper: the training split's poses estimated, its pose files unread
    assert mapped.tracked.all() and (tmp_path / "maps" / "room-mapped.map" / "trajectory.txt").is_file()
    np.testing.assert_allclose(mapped.poses[0], np.eye(4), atol=1e-9)
    from photoloc.maploc.localizer import STAGES

    result = namespace["result"]
    assert (tmp_path / "maps" / "room.map" / "manifest.json").is_file()
    assert result.stage in STAGES and result.pose.shape == (4, 4) and np.isfinite(result.pose).all()
