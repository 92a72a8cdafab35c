"""RL benchmark: SAC environment steps/s with the remote reward (HTTP, Zenoh) against the in-process one.

    .venv/bin/python bench/rl.py [--steps 2000] [--repeats 3] [--runtime torch|onnx] [--out bench/results/rl.json]

Every row trains SB3 SAC (default hyperparameters, `MlpPolicy` on the state observation) on the same
reacher task with the same seed, rewarded by the same encoder version (the `cpu` preset architecture,
random init) against the task's goal image:
- in-process: the encoder loaded with `metric.checkpoint.load_version` and `metric.reward` computed in
  a VecEnv wrapper in this process (the ceiling: no wire, no server);
- http: `ServiceRewardVecEnv` over `RewardClient` (npy bodies) to `dpn serve` (a subprocess);
- zenoh: the same wrapper over `ZenohRewardClient`.
`--runtime onnx` runs every row's encoder on ONNX Runtime: in-process the export the service makes
(metric/onnx_export.py, service/runtime.py's session options), and `dpn serve --runtime onnx`.
Each vector step renders `n_envs` frames and sends them in one request. Two phases per run: the first
`learning_starts` env steps collect with random actions (no gradient updates: the reward's share of the
step is largest), the rest are SAC proper (one gradient step per vector step). Rows are interleaved and
repeated; the table gives the median steps/s and its ratio to in-process. The rewards of the collection
phase (identical actions in every row) are compared across rows as a correctness check.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import httpx
import numpy as np
import torch
import tyro
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from clients.envs import goal_image, make_vec_env, register_goal
from clients.http_client import RewardClient
from clients.sac_options import SacSchedule
from clients.wrappers import IMAGE_KEY, ServiceRewardVecEnv
from metric.checkpoint import load_version, save_version, version_path
from metric.encoder import EncoderConfig, build_encoder
from metric.malloc import keep_freed_memory
from metric.reward import distance, reward_from_distance

ROOT = Path(__file__).resolve().parent.parent
MODEL = "bench"


@dataclass(frozen=True)
class Config(SacSchedule):
    """Benchmark SAC env steps/s with rewards from the service (HTTP, Zenoh) against in-process rewards."""

    # train_freq and gradient_steps: SacSchedule's (SB3's defaults); learning_starts: this benchmark's.

    env: str = "reacher"
    """Environment."""
    task: int = 3
    """Fixed task whose goal image every row is rewarded against."""
    image_size: int = 64
    """Rendered frame side = the encoder's input size (the `cpu` preset architecture otherwise)."""
    n_envs: int = 4
    """Envs per VecEnv: frames per reward request."""
    steps: int = 2000
    """Env steps per run (summed over envs)."""
    repeats: int = 3
    """Runs per row, interleaved across rows (the median is reported)."""
    threads: int = 1
    """torch threads, in this process and the server."""
    seed: int = 0
    """Seed of SAC and the envs (the same for every row)."""
    runtime: Literal["torch", "onnx"] = "torch"
    """What runs the encoder, in this process and in the server alike."""
    learning_starts: int = 800
    """Env steps of random collection before SAC's updates begin (timed as its own phase)."""
    out: Path = Path("bench/results/rl.json")
    """Where the JSON results go."""


class LocalRewardVecEnv(VecEnvWrapper):
    """`ServiceRewardVecEnv`'s reward computed in this process: the encoder and metric.reward, no wire."""

    def __init__(self, venv: VecEnv, version_dir: Path, goal: np.ndarray, runtime: str = "torch") -> None:
        super().__init__(venv)
        loaded = load_version(version_dir)
        self.encoder, self.manifest = loaded.encoder, loaded.manifest
        self.onnx: Any = None
        if runtime == "onnx":
            from metric.onnx_export import ExportKey, cached_export
            from service.runtime import OnnxRunner

            key = ExportKey(loaded.manifest.weights_sha256, loaded.manifest.input.image_size)
            exported = cached_export(self.encoder, key, version_dir.parents[2] / "onnx")
            self.onnx = OnnxRunner(exported.model, torch.get_num_threads())
        self.goal_embedding = self._embed(goal[None])[0]

    def _embed(self, images: np.ndarray) -> torch.Tensor:
        if self.onnx is not None:
            return torch.from_numpy(self.onnx(images))
        with torch.inference_mode():
            embeddings: torch.Tensor = self.encoder(torch.from_numpy(images))
            return embeddings

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        for info in self.venv.reset_infos:
            info.pop(IMAGE_KEY, None)
        return obs

    def step_wait(self) -> VecEnvStepReturn:
        obs, env_rewards, dones, infos = self.venv.step_wait()
        images = np.stack([info.pop(IMAGE_KEY) for info in infos])
        dist = distance(
            self._embed(images),
            self.goal_embedding,
            self.manifest.huber_delta,
            self.manifest.reward_reduction,
        )
        # The reward the service serves for this version: its manifest's transform.
        rewards = reward_from_distance(dist, self.manifest.reward_transform).numpy().astype(np.float32)
        for i, info in enumerate(infos):
            info["env_reward"] = float(env_rewards[i])
            info["dpn_distance"] = float(dist[i])
        return obs, rewards, dones, infos


class StepClock(BaseCallback):
    """perf_counter() at every vector step, to time the collection and the SAC phases apart."""

    def __init__(self) -> None:
        super().__init__()
        self.marks: list[tuple[int, float]] = []

    def _on_training_start(self) -> None:
        self.marks.append((0, time.perf_counter()))

    def _on_step(self) -> bool:
        self.marks.append((self.num_timesteps, time.perf_counter()))
        return True

    def rate(self, start: int, end: int) -> float:
        """Env steps/s between the first marks at or after `start` and `end`."""
        a = next(m for m in self.marks if m[0] >= start)
        b = next((m for m in self.marks if m[0] >= end), self.marks[-1])
        return (b[0] - a[0]) / (b[1] - a[1])


def run(cfg: Config, venv: VecEnv) -> tuple[float, float, np.ndarray]:
    """(collection steps/s, SAC steps/s, rewards of the collection phase [rows, n_envs])."""
    sac = SAC(
        "MlpPolicy",
        venv,
        seed=cfg.seed,
        learning_starts=cfg.learning_starts,
        train_freq=cfg.train_freq,
        gradient_steps=cfg.gradient_steps,
        buffer_size=cfg.steps + cfg.n_envs,
        device="cpu",
        verbose=0,
    )
    clock = StepClock()
    sac.learn(cfg.steps, callback=clock)
    venv.close()
    assert sac.replay_buffer is not None
    rows = cfg.learning_starts // cfg.n_envs
    # The first vector step is left out of the collection phase: it includes SB3's own setup.
    collect = clock.rate(cfg.n_envs, cfg.learning_starts)
    train = clock.rate(cfg.learning_starts + cfg.n_envs, cfg.steps)
    return collect, train, np.array(sac.replay_buffer.rewards[:rows])


# ---------------------------------------------------------------- the server


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextmanager
def dpn_serve(repo: Path, threads: int, runtime: str = "torch") -> Iterator[tuple[str, str]]:
    """`dpn serve` as a subprocess with HTTP and Zenoh on free ports; yields (url, zenoh endpoint)."""
    port, zport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    args = [
        sys.executable, "-m", "dpn", "serve", "--repo", str(repo), "--port", str(port),
        "--goals-db", str(repo.parent / "goals.sqlite"), "--zenoh-listen", endpoint, "--no-zenoh-scouting",
        "--namespace", "bench", "--log-level", "warning", "--torch-threads", str(threads),
        "--poll-interval-s", "0", "--runtime", runtime, "--onnx-cache", str(repo.parent / "onnx"),
    ]  # fmt: skip
    proc = subprocess.Popen(args, cwd=ROOT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"dpn serve exited with {proc.returncode}")
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            if time.monotonic() > deadline:
                raise RuntimeError("dpn serve was not ready in 90 s")
            time.sleep(0.2)
        yield url, endpoint
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


# ---------------------------------------------------------------- the benchmark


def machine() -> dict[str, Any]:
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores_visible": os.cpu_count(),
        "load_average_start": os.getloadavg()[0],
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(Config, args=argv, prog="bench/rl.py")
    torch.set_num_threads(cfg.threads)
    keep_freed_memory()  # what `dpn serve` does by default: the in-process row gets it too
    info = machine()
    started = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        repo = Path(tmp) / "models"
        torch.manual_seed(0)
        config = EncoderConfig(image_size=cfg.image_size, channels=(32, 32, 32, 32), strides=(2, 2, 1, 1))
        save_version(repo, MODEL, build_encoder(config), config, method="dpn")
        goal = goal_image(cfg.env, cfg.task, cfg.image_size)
        with dpn_serve(repo, cfg.threads, cfg.runtime) as (url, endpoint):
            from clients.zenoh_client import ZenohRewardClient

            http = RewardClient(url, model=MODEL)
            zenoh = ZenohRewardClient([endpoint], namespace="bench", model=MODEL)
            goal_id = register_goal(http, cfg.env, cfg.task, cfg.image_size)

            def envs() -> VecEnv:
                return make_vec_env(cfg.env, cfg.task, cfg.image_size, cfg.n_envs)

            makers: dict[str, Callable[[], VecEnv]] = {
                "in-process": lambda: LocalRewardVecEnv(
                    envs(), version_path(repo, MODEL, 1), goal, cfg.runtime
                ),
                "http": lambda: ServiceRewardVecEnv(envs(), http, goal_id),
                "zenoh": lambda: ServiceRewardVecEnv(envs(), zenoh, goal_id),
            }
            results: dict[str, list[tuple[float, float]]] = {name: [] for name in makers}
            rewards: dict[str, np.ndarray] = {}
            for repeat in range(cfg.repeats):
                for name, make in makers.items():
                    collect, train, stored = run(cfg, make())
                    results[name].append((collect, train))
                    rewards.setdefault(name, stored)
                    print(f"  run {repeat + 1} {name}: collection {collect:.0f}, SAC {train:.0f} env steps/s")
            zenoh.close()
            http.close()
    info["load_average_end"] = os.getloadavg()[0]
    info["seconds"] = round(time.monotonic() - started, 1)

    median = {name: np.median(np.array(runs), axis=0) for name, runs in results.items()}
    base = median["in-process"]
    rows = [
        {
            "reward": name,
            "collection_steps_per_s": float(m[0]),
            "collection_ratio": float(m[0] / base[0]),
            "sac_steps_per_s": float(m[1]),
            "sac_ratio": float(m[1] / base[1]),
            "runs": results[name],
        }
        for name, m in median.items()
    ]
    # Relative: float32 rounding of a reward is ~1e-7 of it, whatever its transform's scale.
    local = rewards["in-process"]
    mismatch = {n: float((np.abs(r - local) / np.abs(local)).max()) for n, r in rewards.items()}
    print(
        f"\nSAC on {cfg.env} task {cfg.task}, {cfg.n_envs} envs, {cfg.image_size}px frames, {cfg.steps} steps "
        f"({cfg.learning_starts} random), runtime {cfg.runtime}, median of {cfg.repeats}; load average "
        f"{info['load_average_start']:.1f} -> {info['load_average_end']:.1f}, {info['seconds']} s\n"
    )
    print(
        "| reward | collection steps/s | ratio | SAC steps/s | ratio | max rel. reward diff vs in-process |"
    )
    print("|---|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['reward']} | {row['collection_steps_per_s']:.0f} | {row['collection_ratio']:.2f} "
            f"| {row['sac_steps_per_s']:.0f} | {row['sac_ratio']:.2f} | {mismatch[str(row['reward'])]:.1e} |"
        )
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"config": {k: str(v) for k, v in asdict(cfg).items()}, "machine": info, "rows": rows}
    cfg.out.write_text(json.dumps({**payload, "reward_mismatch": mismatch}, indent=2) + "\n")
    print(f"\n{cfg.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
