"""The ONNX Runtime path: the same rewards as torch for every encoder architecture, and torch (with
the reason in /v1/models) for any version ONNX Runtime cannot serve; never a refused version."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from metric.checkpoint import read_manifest, save_version, version_path
from metric.encoder import EncoderConfig, build_encoder
from metric.onnx_export import ExportKey
from service.serve import main as serve_main
from tests.utils.net import wait_until
from tests.utils.service import (
    direct_embeddings,
    direct_rewards,
    images,
    pngs,
    running,
    settings_for,
)

SIZE = 16
# Every architecture metric/encoder.py builds: the paper's conv stack (layer norm, SiLU), without
# norm and with ReLU, with a linear head (the VAE's mean), with point weights, and raw pixels.
ARCHITECTURES = {
    "conv": EncoderConfig(image_size=SIZE, channels=(4, 4), strides=(2, 1)),
    "conv-relu-nonorm": EncoderConfig(
        image_size=SIZE, channels=(4, 4, 4), strides=(2, 1, 1), norm="none", activation="relu"
    ),
    "conv-head": EncoderConfig(image_size=SIZE, channels=(4, 4), strides=(2, 1), head_dim=5),
    "conv-point-weights": EncoderConfig(image_size=SIZE, channels=(4, 4), strides=(2, 1), point_weights=True),
    "pixel": EncoderConfig(kind="pixel", image_size=SIZE),
}
TOLERANCE = 1e-4  # Settings.onnx_tolerance's default


def save(repo: Path, name: str, config: EncoderConfig, seed: int = 0) -> None:
    torch.manual_seed(seed)
    encoder = build_encoder(config)
    if config.point_weights:
        encoder.point_weights.uniform_(0.5, 2.0)  # as trainer.point_weights leaves them: not all ones
    save_version(repo, name, encoder, config, method="dpn")


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    repo = tmp_path_factory.mktemp("runtime") / "models"
    for seed, (name, config) in enumerate(ARCHITECTURES.items()):
        save(repo, name, config, seed)
    return repo


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One export cache for the module: each architecture is exported once, then read and checked."""
    return tmp_path_factory.mktemp("onnx-cache")


def version_info(client: Any, name: str, version: int = 1) -> dict[str, Any]:
    versions = client.get(f"/v1/models/{name}").json()["versions"]
    info: dict[str, Any] = next(v for v in versions if v["version"] == version)
    return info


def test_onnx_rewards_equal_torch_for_every_architecture(tmp_path: Path, repo: Path, cache: Path) -> None:
    settings = settings_for(repo, goals_db=tmp_path / "goals.sqlite", runtime="onnx", onnx_cache=cache)
    obs, goal = images(6, seed=1, size=SIZE), images(1, seed=2, size=SIZE)[0]
    with running(settings, wait_ready=False) as server, server.client() as client:
        # Five first exports (a few seconds each on a busy box): longer than `running` waits.
        wait_until(
            lambda: client.get("/readyz").json()["active"] == dict.fromkeys(ARCHITECTURES, 1),
            "every model",
            timeout=180,
        )
        for name in ARCHITECTURES:
            info = version_info(client, name)
            assert info["runtime"] == "onnx", (name, info["runtime_reason"])
            assert info["runtime_reason"].startswith("--runtime onnx"), info["runtime_reason"]
            assert 0 <= info["onnx_error"] <= TOLERANCE
            assert info["onnx_speedup"] > 0 and set(info["probe_ms"]) == {"torch", "onnx"}
            body = {"model": name, "images": pngs(obs), "goal_image": pngs(goal[None])[0]}
            r = client.post("/v1/reward", json=body)
            assert r.status_code == 200, r.text
            want_r, want_d = direct_rewards(repo, 1, obs, goal, name=name)
            np.testing.assert_allclose(r.json()["distances"], want_d, rtol=1e-4, atol=1e-5, err_msg=name)
            np.testing.assert_allclose(r.json()["rewards"], want_r, rtol=1e-4, atol=1e-5, err_msg=name)
            r = client.post("/v1/embed", json={"model": name, "images": pngs(obs[:1])})  # batch 1 too
            got = np.asarray(r.json()["embeddings"])
            np.testing.assert_allclose(got, direct_embeddings(repo, 1, obs[:1], name), atol=TOLERANCE)
        # Every export was written to the cache with a sidecar naming the weights it came from.
        sidecars = [json.loads(p.read_text()) for p in cache.glob("*.json")]
        shas = {read_manifest(version_path(repo, n, 1)).weights_sha256 for n in ARCHITECTURES}
        assert {s["weights_sha256"] for s in sidecars} == shas


def torch_served_with(
    tmp_path: Path, repo: Path, cache: Path, reason: str, **overrides: Any
) -> dict[str, Any]:
    """Serve `conv` with `overrides`; it must be served by torch (same embeddings as torch's, to
    rounding) with `reason` in /v1/models, and be neither refused nor failing requests."""
    settings = settings_for(
        repo, model=["conv"], goals_db=tmp_path / "goals.sqlite", onnx_cache=cache, **overrides
    )
    batch = images(3, seed=4, size=SIZE)
    with running(settings) as server, server.client() as client:
        info = version_info(client, "conv")
        assert info["loaded"] and info["active"] and info["refused"] is None
        assert info["runtime"] == "torch"
        assert reason in info["runtime_reason"], info["runtime_reason"]
        r = client.post("/v1/embed", json={"model": "conv", "images": pngs(batch)})
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(
            r.json()["embeddings"], direct_embeddings(repo, 1, batch, "conv"), atol=1e-6
        )
    return info


def test_a_failed_export_is_served_by_torch_with_the_reason(
    tmp_path: Path, repo: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The exporter's own dependency missing (a partial install): the real export path fails.
    monkeypatch.setitem(sys.modules, "onnxscript", None)
    # An empty cache of its own: a cached file needs no exporter.
    info = torch_served_with(tmp_path, repo, tmp_path / "onnx", "ONNX export failed", runtime="onnx")
    assert "onnxscript" in info["runtime_reason"]
    assert info["onnx_error"] is None
    assert not list((tmp_path / "onnx").glob("*.onnx"))


def test_a_disagreeing_export_is_served_by_torch_with_the_reason(
    tmp_path: Path, repo: Path, cache: Path
) -> None:
    # No float32 conv stack computed two ways agrees to 1e-12 on every coordinate.
    info = torch_served_with(
        tmp_path, repo, cache, "disagrees with torch", runtime="onnx", onnx_tolerance=1e-12
    )
    assert info["onnx_error"] > 1e-12


def test_auto_serves_onnx_only_where_faster(tmp_path: Path, repo: Path, cache: Path) -> None:
    info = torch_served_with(
        tmp_path, repo, cache, "below onnx_min_speedup", runtime="auto", onnx_min_speedup=1e6
    )
    assert info["onnx_speedup"] < 1e6 and info["onnx_error"] <= TOLERANCE
    settings = settings_for(
        repo,
        model=["conv"],
        goals_db=tmp_path / "g2.sqlite",
        runtime="auto",
        onnx_cache=cache,
        onnx_min_speedup=0,
    )
    with running(settings) as server, server.client() as client:
        info = version_info(client, "conv")
        assert info["runtime"] == "onnx" and info["runtime_reason"].startswith("auto:")
        assert info["onnx_source"] == "cache"  # exported by the first server, checked again by this one


def test_without_onnxruntime_auto_serves_torch_and_onnx_is_a_startup_error(
    tmp_path: Path, repo: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    torch_served_with(tmp_path, repo, tmp_path / "onnx", "onnxruntime not installed", runtime="auto")
    assert serve_main(["--repo", str(repo), "--runtime", "onnx"]) == 2
    assert "--runtime onnx" in capsys.readouterr().out


def test_a_cached_export_is_checked_again_at_every_load(tmp_path: Path, repo: Path, cache: Path) -> None:
    """A cache entry with a consistent sidecar but another model's graph (as a stale or altered
    file would be) is caught by the comparison with torch, exported again and replaced."""
    names = ("conv", "conv-point-weights")  # the same input size and latent size, other weights
    settings = settings_for(
        repo, model=list(names), runtime="onnx", onnx_cache=cache, goals_db=tmp_path / "g.sqlite"
    )
    with running(settings, wait_ready=False) as server, server.client() as client:  # both in the cache
        wait_until(
            lambda: client.get("/readyz").json()["active"] == dict.fromkeys(names, 1), "both", timeout=120
        )
    stems = {n: ExportKey(read_manifest(version_path(repo, n, 1)).weights_sha256, SIZE).stem() for n in names}
    wrong = (cache / f"{stems['conv-point-weights']}.onnx").read_bytes()
    (cache / f"{stems['conv']}.onnx").write_bytes(wrong)
    sidecar = cache / f"{stems['conv']}.json"
    meta = json.loads(sidecar.read_text())
    sidecar.write_text(json.dumps({**meta, "onnx_sha256": hashlib.sha256(wrong).hexdigest()}))
    settings = settings_for(
        repo, model=["conv"], runtime="onnx", onnx_cache=cache, goals_db=tmp_path / "g2.sqlite"
    )
    batch = images(4, seed=5, size=SIZE)
    with running(settings) as server, server.client() as client:
        info = version_info(client, "conv")
        assert info["runtime"] == "onnx" and info["onnx_source"] == "exported", info
        assert info["onnx_error"] <= TOLERANCE
        r = client.post("/v1/embed", json={"model": "conv", "images": pngs(batch)})
        np.testing.assert_allclose(
            r.json()["embeddings"], direct_embeddings(repo, 1, batch, "conv"), atol=TOLERANCE
        )
    assert (cache / f"{stems['conv']}.onnx").read_bytes() != wrong
