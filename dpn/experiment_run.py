"""One SAC run of `dpn experiment`, as a subprocess: `python -m dpn.experiment_run RUN_FOLDER`.

Reads RUN_FOLDER/spec.json (dpn.sac_run_spec.SacRunSpec), trains SAC with `clients.sac.train` (the
same code as `dpn rl`, which writes train.csv, eval.csv and result.json there; the spec's update
schedule and reward transform are its flags) and adds what the experiment needs on top: progress for the ETA, a rollout of the
final policy (trajectory.npz: its frames, the goal image and the true distance at every step, for the
metric-along-trajectory plot), and finally done.json, the marker a resumed experiment trusts.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from dpn.experiment_plan import DONE, PROGRESS, SPEC, write_json
from dpn.sac_run_spec import SacRunSpec, SpecError

DISTRACTOR_KEY = "final_distractor_displacement"  # clients.sac's result key (pusher; None elsewhere)
ROLLOUT_SEED_OFFSET = 20_000  # away from the training (seed) and evaluation (seed + 10000) env seeds


class Progress(BaseCallback):
    """Writes the env steps done to a file every `every` steps, for the experiment's ETA."""

    def __init__(self, path: Path, every: int = 100) -> None:
        super().__init__()
        self.path, self.every, self.next_at = path, every, every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_at:
            self.next_at += self.every
            tmp = self.path.with_name(self.path.name + ".tmp")
            tmp.write_text(str(self.num_timesteps))
            tmp.replace(self.path)
        return True


class FinalRollout(BaseCallback):
    """When training ends: one deterministic episode of the final policy, rendered at `image_size`."""

    def __init__(self, env: str, task: int, image_size: int, seed: int, path: Path) -> None:
        super().__init__()
        self.env, self.task, self.image_size, self.seed, self.path = env, task, image_size, seed, path

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        from clients.envs import make_env

        env = make_env(self.env, self.task, self.image_size, render=True)
        try:
            obs, info = env.reset(seed=self.seed)
            images, distances = [info["image"]], [info["goal_distance"]]
            done = False
            while not done:
                action, _ = self.model.predict(obs, deterministic=True)
                obs, _, terminated, truncated, info = env.step(action)
                images.append(info["image"])
                distances.append(info["goal_distance"])
                done = bool(terminated or truncated)
            goal = env.unwrapped.goal_image()  # type: ignore[attr-defined]
        finally:
            env.close()
        tmp = self.path.with_name(self.path.stem + ".tmp.npz")
        np.savez_compressed(
            tmp,
            images=np.stack(images).astype(np.uint8),
            goal_image=np.asarray(goal, dtype=np.uint8),
            true_distance=np.asarray(distances, dtype=np.float64),
        )
        tmp.replace(self.path)


def run(folder: Path) -> dict[str, Any]:
    from clients.sac import train

    spec = SacRunSpec.read(folder)
    (folder / DONE).unlink(missing_ok=True)
    rollout_seed = spec.seed + ROLLOUT_SEED_OFFSET
    callbacks = [
        Progress(folder / PROGRESS),
        FinalRollout(spec.env, spec.task, spec.image_size, rollout_seed, folder / "trajectory.npz"),
    ]
    result = train(spec.sac_config(folder), callbacks)
    keys = ("final_goal_distance", "final_goal_distance_std", "steps", "seconds", "reward_transform")
    summary = {k: result[k] for k in keys} | {DISTRACTOR_KEY: result.get(DISTRACTOR_KEY)}
    record = {"spec": spec.to_dict(), "result": {**summary, "model_version": result["model_version"]}}
    write_json(folder / DONE, record)
    return result


def main(argv: list[str]) -> int:
    if len(argv) != 1 or not (Path(argv[0]) / SPEC).is_file():
        print(f"usage: python -m dpn.experiment_run RUN_FOLDER (holding {SPEC})", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        result = run(Path(argv[0]))
    except SpecError as exc:  # a spec.json this version did not write: say which key, not a KeyError
        print(f"dpn.experiment_run: error: {exc}", file=sys.stderr)
        return 2
    print(f"final true goal distance {result['final_goal_distance']:.4f} m after {result['steps']} steps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
