"""Bad versions in the repository are refused; the active one keeps serving and /readyz stays ready."""

from __future__ import annotations

import json
import os
import pickle
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from metric.checkpoint import MANIFEST, WEIGHTS, list_versions, sha256_file, version_path
from metric.encoder import build_encoder
from tests.utils.service import (
    CONFIG,
    MODEL,
    Server,
    add_version,
    images,
    make_repo,
    pngs,
    running,
    settings_for,
    wait_until,
)


class Bomb:
    """Unpickling this writes a marker file: proof that a pickle was (or was not) loaded."""

    marker = ""

    def __reduce__(self) -> tuple[Callable[..., object], tuple[str]]:
        return (os.system, (f"touch {self.marker}",))


def rehash(folder: Path) -> None:
    manifest = json.loads((folder / MANIFEST).read_text())
    manifest["weights_sha256"] = sha256_file(folder / WEIGHTS)
    (folder / MANIFEST).write_text(json.dumps(manifest))


def renumber(folder: Path, version: int) -> None:
    manifest = json.loads((folder / MANIFEST).read_text())
    manifest["version"] = version  # outside the hashed weights: the folder stays good
    (folder / MANIFEST).write_text(json.dumps(manifest))


def another_version(folder: Path) -> None:
    """A copy of version 1's folder under a new number (a hand-made rollback gone wrong): served as
    that number, it would answer requests pinned to it with version 1's weights."""
    renumber(folder, 1)


def truncated(folder: Path) -> None:
    data = (folder / WEIGHTS).read_bytes()
    (folder / WEIGHTS).write_bytes(data[: len(data) // 2])
    rehash(folder)  # so the failure is the file itself, not only its hash


def hash_mismatch(folder: Path) -> None:
    data = bytearray((folder / WEIGHTS).read_bytes())
    data[-1] ^= 0xFF
    (folder / WEIGHTS).write_bytes(bytes(data))


def unknown_architecture(folder: Path) -> None:
    manifest = json.loads((folder / MANIFEST).read_text())
    manifest["architecture"]["kind"] = "vision_transformer"
    (folder / MANIFEST).write_text(json.dumps(manifest))


def pickle_weights(folder: Path) -> None:
    Bomb.marker = str(folder.parent.parent.parent / "pickle-was-loaded")
    (folder / WEIGHTS).write_bytes(pickle.dumps({"weights": Bomb()}))
    rehash(folder)


def torch_pickle_weights(folder: Path) -> None:
    torch.save(build_encoder(CONFIG).state_dict(), folder / WEIGHTS)  # torch's zip of pickles
    rehash(folder)


def nan_weights(folder: Path) -> None:
    encoder = build_encoder(CONFIG)
    state = {k: torch.full_like(v, float("nan")) for k, v in encoder.state_dict().items()}
    save_file(state, str(folder / WEIGHTS))
    rehash(folder)


CASES: dict[str, tuple[Callable[[Path], None], str]] = {
    "truncated weights": (truncated, "not a safetensors file"),
    "hash mismatch": (hash_mismatch, "sha256 does not match"),
    "unknown architecture": (unknown_architecture, "unknown architecture"),
    "pickle as weights": (pickle_weights, "not a safetensors file"),
    "torch.save as weights": (torch_pickle_weights, "not a safetensors file"),
    "NaN weights": (nan_weights, "NaN"),
    "manifest of another version": (another_version, "says version 1 but its folder is version"),
}


@pytest.fixture(scope="module")
def poll_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    repo = make_repo(tmp_path_factory.mktemp("refused"), versions=1)
    with running(settings_for(repo, poll_interval_s=0.1)) as handle:
        yield handle


@pytest.mark.parametrize("case", list(CASES))
def test_a_bad_version_is_refused_and_the_active_one_serves_on(poll_server: Server, case: str) -> None:
    corrupt, reason = CASES[case]
    repo = poll_server.settings.repo
    with poll_server.client() as client:
        refused_before = refused_count(client.get("/metrics").text)
        # Corrupted in a scratch repository, then moved in whole: the poller never sees it half-made.
        scratch = repo.parent / f"scratch-{case.replace(' ', '-')}"
        made = add_version(scratch, seed=7)
        bad = max(list_versions(repo, MODEL)) + 1
        renumber(version_path(scratch, MODEL, made), bad)  # so that only `corrupt` is wrong with it
        corrupt(version_path(scratch, MODEL, made))
        version_path(scratch, MODEL, made).rename(version_path(repo, MODEL, bad))

        def refused_reason() -> str | None:
            versions = client.get(f"/v1/models/{MODEL}").json()["versions"]
            return next((v["refused"] for v in versions if v["version"] == bad), None)

        wait_until(lambda: refused_reason() is not None, f"version {bad} to be refused")
        assert reason in (refused_reason() or ""), refused_reason()
        # Named as <name>/<version>/<file>: the server's folders are none of the client's business.
        assert str(repo.parent) not in (refused_reason() or "")
        assert client.get("/readyz").json() == {"ready": True, "active": {MODEL: 1}}
        assert refused_count(client.get("/metrics").text) == refused_before + 1
        r = client.post("/v1/embed", json={"images": pngs(images(2))})
        assert r.status_code == 200 and r.json()["version"] == 1
        # Asking for it explicitly gets the reason, not a switch.
        r = client.post(f"/v1/models/{MODEL}/activate", json={"version": bad}, headers=poll_server.admin())
        assert r.status_code == 409 and reason in r.json()["detail"], r.text
        r = client.post("/v1/embed", json={"images": pngs(images(1)), "version": bad})
        assert r.status_code == 409 and "refused" in r.json()["detail"]
        assert client.get("/readyz").json()["active"] == {MODEL: 1}
    assert not (repo.parent / "pickle-was-loaded").exists()


def refused_count(metrics: str) -> float:
    for line in metrics.splitlines():
        if line.startswith('dpn_refused_versions_total{model="reacher"}'):
            return float(line.split()[-1])
    return 0.0


def test_an_empty_repository_is_alive_but_not_ready(tmp_path: Path) -> None:
    repo = tmp_path / "models"
    repo.mkdir()
    with (
        running(settings_for(repo, poll_interval_s=0.1), wait_ready=False) as server,
        server.client() as client,
    ):
        assert client.get("/healthz").status_code == 200
        assert client.get("/readyz").status_code == 503
        r = client.post("/v1/embed", json={"images": pngs(images(1))})
        assert r.status_code == 503 and "no model" in r.json()["detail"]
        add_version(repo, seed=3)
        wait_until(lambda: client.get("/readyz").status_code == 200, "the first version to load")
