"""Which action dimensions does the camera see? Per dim, the frame change one recorded step of it causes.

    python experiments/action_visibility.py --data data/gym-pusher-k4 --trials 40

For a gymnasium MuJoCo env collected with `dpn collect --env gym:<id>`: the env is rebuilt from the
dataset's manifest (the same kwargs, camera, frame size and action repeat K), driven to a random state
by random actions, and from that one state the step is taken twice, once with dim d at its low bound
and once at its high bound, the other dims at a shared random draw; the mean |frame_low - frame_high|
is what dim d alone changes in what the camera sees. Divided by a random step's mean frame change it
reads as "a share of a step": near 0, the dim moves nothing in view (a wrist roll seen from above),
and no frame-based metric can be asked to recover it.

The restore uses MuJoCo's `set_state(qpos, qvel)`, so only envs that have it (gymnasium's MuJoCo envs)
are measured; the data check (sim/data_check.py) is the env-free, dataset-only counterpart.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sim.gym_env import GymSource, GymSpec


def collection_spec(manifest: dict[str, Any], data: Path) -> GymSpec:
    """The env `dpn collect` recorded `data` from (camera or views, actions, start pose), no time limit."""
    if not str(manifest.get("env", "")).startswith("gym:"):
        raise SystemExit(f"--data {data}: not a `dpn collect --env gym:<id>` dataset")
    # The step budget of one trial outlasts an episode's: lift the env's time limit for the probe.
    kwargs = {k: v for k, v in manifest["env_kwargs"].items() if k not in ("width", "height")}
    control = manifest.get("action_scale", {})
    joint_velocity = control.get("kind") == "joint-velocity"
    return GymSpec(
        manifest["env_id"],
        json.dumps({**kwargs, "max_episode_steps": 10**6}),
        tuple(manifest.get("imports", [])),
        int(manifest["image_size"]),
        manifest.get("camera"),
        control="joint-velocity" if joint_velocity else "env",
        joint_speed=float(control.get("joint_speed", 2.0)),
        start_pose=(manifest.get("start_pose") or {}).get("kind", "env"),
        views=json.dumps(manifest["views"]) if manifest.get("views") else None,
    )


def visibility(data: Path, trials: int, seed: int = 0) -> tuple[float, np.ndarray, np.ndarray]:
    """(a random step's mean frame change, per dim the flip's mean change, per dim its changed-pixel share)."""
    manifest = json.loads((data / "dataset.json").read_text())
    spec = collection_spec(manifest, data)
    source = GymSource(spec)  # the collection's own action semantics: scaled, or target joint speeds
    unwrapped = source.env.unwrapped
    if not hasattr(unwrapped, "set_state"):
        raise SystemExit(f"gym:{spec.env_id}: has no set_state(qpos, qvel); only MuJoCo envs are measured")
    repeat, length = int(manifest.get("action_repeat", 1)), int(manifest["length"])
    low, high = source.action_space.low.astype(np.float64), source.action_space.high.astype(np.float64)
    rng = np.random.default_rng(seed)

    def frame() -> np.ndarray:
        return source.render().astype(np.float64)

    def step(action: np.ndarray) -> None:
        for _ in range(repeat):
            source.step(action)

    step_change, flip, flip_pixels = [], np.zeros(len(low)), np.zeros(len(low))
    for trial in range(trials):
        source.reset(seed=seed + trial)
        for _ in range(int(rng.integers(0, length))):  # a state from anywhere along an episode
            step(rng.uniform(low, high))
        qpos, qvel = unwrapped.data.qpos.copy(), unwrapped.data.qvel.copy()
        shared, before = rng.uniform(low, high), frame()
        for d in range(len(low)):
            ends = []
            for bound in (low[d], high[d]):
                unwrapped.set_state(qpos, qvel)
                action = shared.copy()
                action[d] = bound
                step(action)
                ends.append(frame())
            diff = np.abs(ends[0] - ends[1])
            flip[d] += diff.mean() / trials
            flip_pixels[d] += (diff.max(axis=-1) > 8).mean() / trials
        unwrapped.set_state(qpos, qvel)
        step(shared)
        step_change.append(np.abs(frame() - before).mean())
    source.close()
    return float(np.mean(step_change)), flip, flip_pixels


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--data", type=Path, required=True, help="a dpn collect --env gym:<id> dataset folder"
    )
    parser.add_argument("--trials", type=int, default=40, help="random states measured")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    step, flip, pixels = visibility(args.data, args.trials, args.seed)
    print(f"{args.data}: a random recorded step changes the frame by {step:.2f}/255 on average")
    print("| dim | flip change /255 | share of a step | pixels changed |")
    print("|---|---:|---:|---:|")
    for d in range(len(flip)):
        print(f"| d{d} | {flip[d]:.2f} | {flip[d] / step:.2f} | {100 * pixels[d]:.2f}% |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
