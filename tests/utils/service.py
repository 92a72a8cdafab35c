"""Helpers that run the real service: uvicorn on a free loopback port, real Zenoh peers on tcp/127.0.0.1.

Models are small untrained encoders written with `metric.checkpoint.save_version` (distinct seeds, so
each version computes different embeddings and a reply's version label can be checked by its values).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

import httpx
import numpy as np
import torch
import uvicorn

from metric.checkpoint import load_version, read_manifest, save_version, version_path
from metric.encoder import EncoderConfig, build_encoder
from metric.reward import RewardTransform, distance, reward_from_distance
from metric.wire import encode_png
from service.app import create_app
from service.settings import Settings
from tests.utils.net import free_port, wait_until

SIZE = 32
MODEL = "reacher"
TOKEN = "test-admin-token"
CONFIG = EncoderConfig(image_size=SIZE, channels=(8, 8, 8, 8))


def add_version(repo: Path, name: str = MODEL, seed: int = 0, **fields: Any) -> int:
    torch.manual_seed(seed)
    return save_version(repo, name, build_encoder(CONFIG), CONFIG, method="dpn", **fields).version


def make_repo(root: Path, versions: int = 2) -> Path:
    repo = root / "models"
    for seed in range(versions):
        add_version(repo, seed=seed)
    return repo


def images(n: int, seed: int = 0, size: int = SIZE) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def pngs(batch: np.ndarray) -> list[str]:
    return [encode_png(image) for image in batch]


def direct_embeddings(repo: Path, version: int, batch: np.ndarray, name: str = MODEL) -> np.ndarray:
    """The reference: a forward pass of the version loaded straight from the repository."""
    encoder = load_version(version_path(repo, name, version)).encoder
    with torch.inference_mode():
        return encoder(torch.from_numpy(batch.copy())).numpy()


def direct_rewards(
    repo: Path,
    version: int,
    obs: np.ndarray,
    goal: np.ndarray,
    transform: RewardTransform | None = None,
    name: str = MODEL,
) -> tuple[np.ndarray, np.ndarray]:
    """The reference (rewards, distances) of `obs` against `goal`: the version's manifest says the
    Huber delta, the reduction and, unless `transform` is given, the reward transform (save_version
    writes "neg-distance" unless told otherwise, an old manifest without the field means "paper")."""
    manifest = read_manifest(version_path(repo, name, version))
    emb = direct_embeddings(repo, version, np.concatenate([obs, goal[None]]), name)
    dist = distance(
        torch.from_numpy(emb[:-1]), torch.from_numpy(emb[-1]), manifest.huber_delta, manifest.reward_reduction
    )
    return reward_from_distance(dist, transform or manifest.reward_transform).numpy(), dist.numpy()


class Server(NamedTuple):
    url: str
    settings: Settings
    app: Any

    def client(self, **kwargs: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30, **kwargs)

    def admin(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {TOKEN}"}


def settings_for(repo: Path, **overrides: Any) -> Settings:
    values: dict[str, Any] = {
        "repo": repo,
        "port": free_port(),
        "goals_db": repo.parent / "goals.sqlite",
        "admin_token": TOKEN,
        "max_batch": 16,
        "max_delay_ms": 5.0,
        "max_body_bytes": 256 << 10,
        "poll_interval_s": 0.0,
        "zenoh": False,
        "zenoh_scouting": False,
        "torch_threads": 1,
        "log_level": "warning",
    }
    values.update(overrides)
    return Settings(**values)


@contextmanager
def running(settings: Settings, wait_ready: bool = True) -> Iterator[Server]:
    """Run the app under uvicorn in a thread until the block ends."""
    app = create_app(settings)
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=settings.port, log_level="warning", lifespan="on")
    )
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{settings.port}"
    handle = Server(url, settings, app)
    try:
        deadline = time.monotonic() + 30
        while not server.started:
            assert thread.is_alive(), "uvicorn stopped while starting"
            assert time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.01)
        if wait_ready:
            wait_until(lambda: httpx.get(f"{url}/readyz").status_code == 200, "the service to be ready")
        yield handle
    finally:
        server.should_exit = True
        thread.join(timeout=30)


Activation = tuple[float, float, int]  # (activate call start, call end, version)


def cycle_versions(
    server: Server, swaps: int, activations: list[Activation], versions: tuple[int, ...] = (1, 2, 3)
) -> None:
    """Activate `versions` in turn `swaps` times over HTTP (forward and back), recording each call."""
    with server.client() as admin:
        for i in range(swaps):
            version = versions[i % len(versions)]
            start = time.monotonic()
            r = admin.post(f"/v1/models/{MODEL}/activate", json={"version": version}, headers=server.admin())
            assert r.status_code == 200, r.text
            activations.append((start, time.monotonic(), version))
            time.sleep(0.05)


def possible_versions(activations: list[Activation], start: float, end: float) -> set[int]:
    """Versions that may have been active during [start, end], given the recorded activations."""
    possible = set()
    for i, (a_start, _, version) in enumerate(activations):
        replaced_before = i + 1 < len(activations) and activations[i + 1][1] < start
        if a_start <= end and not replaced_before:
            possible.add(version)
    return possible


def zenoh_peer(connect: str) -> Any:
    """A client-side Zenoh session: peer mode, scouting off, connected to `connect` only."""
    import zenoh

    from metric.zenoh_config import zenoh_config

    return zenoh.open(zenoh_config("peer", connect=[connect], multicast_scouting=False))


@contextmanager
def zenoh_service(repo: Path, namespace: str, **overrides: Any) -> Iterator[tuple[Server, Any, str]]:
    """The service with Zenoh on a free loopback port, and a peer session that has seen its token.

    Yields (server, session, endpoint); `overrides` go to `settings_for`.
    """
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = settings_for(repo, zenoh=True, zenoh_listen=[endpoint], namespace=namespace, **overrides)
    with running(settings) as server:
        session = zenoh_peer(endpoint)
        try:
            wait_until(
                lambda: list(session.liveliness().get(f"{namespace}/service/*", timeout=2)), "the token"
            )
            yield server, session, endpoint
        finally:
            session.close()


def json_err(payload: bytes) -> dict[str, Any]:
    value: dict[str, Any] = json.loads(payload)
    return value
