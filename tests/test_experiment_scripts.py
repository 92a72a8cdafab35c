"""The measurement scripts docs/results.md cites for gym envs run on the datasets `dpn collect` writes."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from sim.collect import main as collect
from sim.gym_env import GymSource
from tests.utils.scripts import load_script

VIEW = {"distance": 1.6, "elevation": -90, "azimuth": 90, "lookat": [0.2, -0.3, -0.3]}
SIDE = {"distance": 1.5, "elevation": -15, "azimuth": 90, "lookat": [0.3, -0.3, -0.1]}


@pytest.fixture(scope="module")
def three_views(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Pusher-v5 in joint speeds, three views in a 2 x 2 grid (its last cell black)."""
    out = tmp_path_factory.mktemp("scripts") / "views"
    args = ["--env", "gym:Pusher-v5", "--episodes", "12", "--length", "3", "--size", "32"]
    args += ["--control", "joint-velocity", "--action-repeat", "2", "--out", str(out)]
    assert collect([*args, "--views", json.dumps([VIEW, SIDE, VIEW])]) == 0
    return out


def test_action_visibility_rebuilds_the_collected_env_views_included(
    three_views: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    script = load_script("experiments/action_visibility.py")
    manifest = json.loads((three_views / "dataset.json").read_text())
    source = GymSource(script.collection_spec(manifest, three_views))
    try:
        source.reset(seed=0)
        frame = source.render()
    finally:
        source.close()
    assert frame.shape == (32, 32, 3) and frame[16:, 16:].max() == 0 and frame[:16, :16].max() > 0
    assert source.joint_control is not None  # the collection's joint speeds, not the env's torques
    assert script.main(["--data", str(three_views), "--trials", "2"]) == 0
    rows = re.findall(r"^\| d(\d) \| (\d+\.\d+) \|", capsys.readouterr().out, re.M)
    assert [int(d) for d, _ in rows] == list(range(7)) and max(float(v) for _, v in rows) > 0


def test_frame_probe_scores_every_dim_on_held_out_steps(
    three_views: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    script = load_script("experiments/frame_probe.py")
    assert script.main(["--data", str(three_views), "--steps", "4", "--every", "2", "--state"]) == 0
    out = capsys.readouterr().out
    scores = [np.array(line.split(", "), float) for line in re.findall(r"per dim ([-\d., ]+)$", out, re.M)]
    assert len(scores) == 3 and all(s.shape == (7,) and np.isfinite(s).all() for s in scores)
    np.testing.assert_allclose(scores[2], np.minimum(scores[0], scores[1]), atol=0.006)  # the best of each
