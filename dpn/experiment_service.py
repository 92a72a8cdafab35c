"""The experiment's reward service: `dpn serve` as a subprocess on loopback, and what is asked of it.

It serves every model of the experiment's repository on free ports (HTTP always, Zenoh when that is
the transport), holds each task's goal image (PUT /v1/goals), and after the SAC runs measures every
served metric along each final policy's rollout, so those numbers are the ones SAC was rewarded with.
"""

from __future__ import annotations

import json
import socket
import subprocess
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

from dpn.experiment_plan import Run, child_env, dpn_command, write_json

METRIC_DISTANCES = "metric_distances.json"
READY_TIMEOUT_S = 180.0


class StageError(Exception):
    """A stage could not finish (a subprocess failed, the service did not start); exit code 1."""


class LoopbackService(NamedTuple):
    """The `dpn serve` an experiment started on loopback: its HTTP URL and Zenoh endpoint."""

    url: str
    zenoh_endpoint: str | None


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def served_versions(models: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """What identifies each model's served version (its number and weights)."""
    return {m: {"version": v["version"], "weights_sha256": v["weights_sha256"]} for m, v in models.items()}


@contextmanager
def serve(
    repo: Path, folder: Path, transport: str, models: Mapping[str, Mapping[str, Any]]
) -> Iterator[LoopbackService]:
    """Run `dpn serve` until the block ends; yields once it is ready and serves exactly `models`."""
    import httpx

    from clients.http_client import RewardClient

    folder.mkdir(parents=True, exist_ok=True)
    port = free_port()
    args = ["--repo", str(repo), "--port", str(port), "--goals-db", str(folder / "goals.sqlite")]
    # No polling: the versions are fixed for the whole experiment; one thread: SAC runs own the cores.
    args += ["--poll-interval-s", "0", "--torch-threads", "1", "--log-level", "warning"]
    endpoint = None
    if transport == "zenoh":
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        args += ["--zenoh-listen", endpoint, "--no-zenoh-scouting"]
    else:
        args += ["--no-zenoh"]
    url = f"http://127.0.0.1:{port}"
    log_path = folder / "serve.log"
    with open(log_path, "ab") as log:
        process = subprocess.Popen(
            dpn_command("serve", *args), stdout=log, stderr=subprocess.STDOUT, env=child_env()
        )
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while True:
            if process.poll() is not None:
                raise StageError(f"dpn serve exited with {process.returncode}:\n{tail(log_path)}")
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise StageError(f"dpn serve was not ready after {READY_TIMEOUT_S:.0f} s:\n{tail(log_path)}")
            time.sleep(0.3)
        with RewardClient(url, timeout_s=30) as client:
            # Ready means one model answers; the others may still be loading (an ONNX export takes
            # seconds each), so wait for each to be active, and fail at once on a wrong version.
            for method, model in models.items():
                while (active := client.model_info(method).active) is None:
                    if process.poll() is not None or time.monotonic() > deadline:
                        raise StageError(f"dpn serve did not load {method}:\n{tail(log_path)}")
                    time.sleep(0.3)
                if active != model["version"]:
                    raise StageError(f"the service serves {method} version {active}, not {model['version']}")
        yield LoopbackService(url, endpoint)
    finally:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()


def register_goals(
    service: LoopbackService, env: str, tasks: Sequence[int], sizes: Sequence[int]
) -> list[str]:
    """PUT each task's goal image (the env's `goal_image()`) at every served image size."""
    from clients.envs import register_goal
    from clients.http_client import RewardClient

    with RewardClient(service.url, timeout_s=30) as client:
        return [register_goal(client, env, task, size) for size in sizes for task in tasks]


def distances_current(folder: Path, models: Mapping[str, Mapping[str, Any]]) -> bool:
    try:
        return bool(json.loads((folder / METRIC_DISTANCES).read_text())["models"] == served_versions(models))
    except (OSError, json.JSONDecodeError, KeyError):
        return False


def measure_rollouts(
    service: LoopbackService, models: Mapping[str, Mapping[str, Any]], runs: Sequence[Run], out: Path
) -> int:
    """Every served metric's distance to the goal along each run's final-policy rollout; returns how many."""
    import numpy as np

    from clients.http_client import RewardClient

    measured = 0
    with RewardClient(service.url, timeout_s=60) as client:
        for run in runs:
            folder = run.folder(out)
            if distances_current(folder, models):
                continue
            with np.load(folder / "trajectory.npz") as rollout:
                images, goal, true = rollout["images"], rollout["goal_image"], rollout["true_distance"]
            distances = {
                method: client.reward(
                    images, goal_image=goal, model=method, version=model["version"]
                ).distances
                for method, model in models.items()
                if model["image_size"] == images.shape[1]
            }
            write_json(folder / METRIC_DISTANCES, {
                "models": served_versions(models), "true_distance": [float(x) for x in true],
                "distances": {m: [float(x) for x in d] for m, d in distances.items()},
            })  # fmt: skip
            measured += 1
    return measured
