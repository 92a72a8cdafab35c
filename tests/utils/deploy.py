"""Helpers of the deployment tests: free ports, a small model repository, `dpn serve` subprocesses."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import torch
from prometheus_client.parser import text_string_to_metric_families

from metric.checkpoint import load_version, version_path
from metric.reward import distance, reward_from_distance
from tests.utils.net import free_port, wait_until
from tests.utils.service import SIZE, add_version, images

__all__ = [
    "MODEL",
    "ROOT",
    "SIZE",
    "TOKEN",
    "Reference",
    "Replica",
    "add_version",
    "free_port",
    "images",
    "wait_until",
]

ROOT = Path(__file__).resolve().parents[2]
MODEL = "tiny"
TOKEN = "deploy-test-token"


class Reference:
    """Rewards and distances computed in this process from the repository, to check served ones by."""

    def __init__(self, repo: Path) -> None:
        self.repo = repo
        self._encoders: dict[int, Any] = {}

    def reward(self, version: int, frames: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if version not in self._encoders:
            self._encoders[version] = load_version(version_path(self.repo, MODEL, version))
        loaded = self._encoders[version]
        with torch.inference_mode():
            emb = loaded.encoder(torch.from_numpy(np.concatenate([frames, goal[None]])))
        dist = distance(emb[:-1], emb[-1], loaded.manifest.huber_delta, loaded.manifest.reward_reduction)
        return reward_from_distance(dist, loaded.manifest.reward_transform).numpy(), dist.numpy()


class Replica:
    """One `dpn serve` subprocess, as a user runs it."""

    def __init__(self, args: Sequence[str], port: int, env: dict[str, str] | None = None) -> None:
        self.url = f"http://127.0.0.1:{port}"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "dpn", "serve", *args, "--port", str(port)],
            cwd=ROOT,
            env={**os.environ, "DPN_ADMIN_TOKEN": TOKEN, **(env or {})},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )

    def get(self, path: str) -> httpx.Response | None:
        if self.proc.poll() is not None:
            out = self.proc.stdout.read() if self.proc.stdout else ""
            raise AssertionError(f"dpn serve exited with {self.proc.returncode}:\n{out}")
        try:
            return httpx.get(self.url + path, timeout=5)
        except httpx.TransportError:
            return None

    def ready(self) -> bool:
        response = self.get("/readyz")
        return response is not None and response.status_code == 200

    def active(self) -> int | None:
        response = self.get(f"/v1/models/{MODEL}")
        return None if response is None else response.json()["active"]

    def zenoh_answered(self, endpoint: str) -> float:
        """Zenoh queries of `endpoint` this replica answered with 200, from its Prometheus metrics."""
        response = self.get("/metrics")
        assert response is not None and response.status_code == 200
        for family in text_string_to_metric_families(response.text):
            for sample in family.samples:
                if sample.name == "dpn_requests_total" and sample.labels == {
                    "transport": "zenoh",
                    "endpoint": endpoint,
                    "status": "200",
                }:
                    return float(sample.value)
        return 0.0

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            out, _ = self.proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        return out or ""
