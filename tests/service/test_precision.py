"""bf16 serving: a version runs in bf16 only where it is both accurate enough and faster, and says which."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from metric.checkpoint import load_version, version_path
from service.served import ServedVersion
from tests.utils.service import MODEL, direct_embeddings, images, make_repo, pngs, running, settings_for


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_repo(tmp_path_factory.mktemp("precision"), versions=1)


def served(repo: Path) -> ServedVersion:
    loaded = load_version(version_path(repo, MODEL, 1))
    return ServedVersion(MODEL, 1, loaded.encoder, loaded.manifest, torch.device("cpu"))


@pytest.mark.parametrize(
    ("tolerance", "min_speedup", "precision", "timed"),
    [
        (1.0, 0.0, "bf16", False),  # accuracy only: any CPU runs bf16 autocast
        (1.0, 1e6, "fp32", True),  # no CPU is a million times faster in bf16
        (1e-9, 0.0, "fp32", False),  # bf16 rounding alone moves embeddings by more than 1e-9
    ],
)
def test_try_bf16_needs_both_accuracy_and_speed(
    repo: Path, tolerance: float, min_speedup: float, precision: str, timed: bool
) -> None:
    version = served(repo)
    version.try_bf16([], tolerance, min_speedup)
    assert version.precision == precision
    assert version.bf16_error is not None and 0 < version.bf16_error < 1
    assert (version.bf16_speedup is not None) == timed
    if timed:
        assert version.bf16_speedup is not None and version.bf16_speedup > 0


@pytest.mark.parametrize("min_speedup", [0.0, 1e6])
def test_served_precision_is_reported_and_used(tmp_path: Path, repo: Path, min_speedup: float) -> None:
    settings = settings_for(
        repo,
        goals_db=tmp_path / "goals.sqlite",
        precision="bf16",
        bf16_tolerance=1.0,
        bf16_min_speedup=min_speedup,
    )
    with running(settings) as server, server.client() as client:
        (info,) = client.get(f"/v1/models/{MODEL}").json()["versions"]
        expected = "bf16" if min_speedup == 0 else "fp32"
        assert info["precision"] == expected
        assert 0 < info["bf16_error"] < 1
        assert (info["bf16_speedup"] is None) == (min_speedup == 0)
        batch = images(4, seed=3)
        reply = client.post("/v1/embed", json={"images": pngs(batch)})
        assert reply.status_code == 200, reply.text
        gap = np.abs(np.asarray(reply.json()["embeddings"]) - direct_embeddings(repo, 1, batch)).max()
        if expected == "fp32":
            assert gap < 1e-5
        else:  # bf16 rounding shows, within the tolerance it was admitted under
            assert 1e-5 < gap <= 1.0
