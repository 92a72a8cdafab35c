"""How sim is put together: one env base that the three envs fill in, one sha256 of files shared with
metric (without metric.checkpoint's torch), and no benchmark script named after a package."""

from __future__ import annotations

import ast
import hashlib
import sys
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces

import metric.checkpoint
import metric.digest
import sim.dataset
from sim.mujoco_env import MujocoEnv
from sim.pusher import PusherEnv
from sim.reacher import ReacherEnv
from sim.rope import RopeEnv

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("dpn", "metric", "sim", "trainer", "service", "clients")


@pytest.mark.parametrize("cls", [ReacherEnv, PusherEnv, RopeEnv], ids=lambda cls: cls.__name__)
def test_the_envs_fill_in_one_base(cls: type[MujocoEnv]) -> None:
    """The episode loop, the spaces and the goal-image cache are MujocoEnv's; an env adds only its own."""
    shared = {"reset", "step", "goal_image", "render", "render_data", "close", "dt"}
    assert not shared & set(vars(cls)), f"{cls.__name__} redefines {sorted(shared & set(vars(cls)))}"
    own = {"_start_episode", "_obs", "_info", "_goal_key", "_pose_goal", "true_positions", "episode_extras"}
    assert own <= set(vars(cls)), f"{cls.__name__} lacks {sorted(own - set(vars(cls)))}"
    env = cls(render_mode=None)
    assert env.observation_space == spaces.Box(-cls.OBS_HIGH, cls.OBS_HIGH, dtype=np.float32)
    assert env.action_space == spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    env.close()


def test_one_sha256_of_files(tmp_path: Path) -> None:
    assert sim.dataset.sha256_file is metric.checkpoint.sha256_file is metric.digest.sha256_file
    data = bytes(range(256)) * 5000  # over one chunk
    (tmp_path / "f").write_bytes(data)
    assert metric.digest.sha256_file(tmp_path / "f", chunk=1000) == hashlib.sha256(data).hexdigest()


def test_the_shared_digest_imports_only_the_standard_library() -> None:
    """So that sim.dataset (`dpn collect`, `dpn import`) gets it without torch, and metric imports no sim."""
    tree = ast.parse((ROOT / "metric" / "digest.py").read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert imported <= set(sys.stdlib_module_names) | {"__future__"}, imported


def test_no_benchmark_script_shadows_a_package() -> None:
    """`python bench/x.py` puts bench/ first on sys.path: a bench/sim.py would be imported as `sim`."""
    assert not [name for name in PACKAGES if (ROOT / "bench" / f"{name}.py").exists()]
