"""Bad versions dropped into the repository while the service is under load: each is refused, with its
reason, and the active version keeps answering every request (none fails, none moves to the bad one).

The versions are written the careless way, file by file into a folder named like the next version,
so the poller may also meet them half-written; that must be refused just the same.
"""

from __future__ import annotations

import json
import pickle
import threading
from collections.abc import Callable
from pathlib import Path

import torch
from safetensors.torch import save_file

from metric.checkpoint import MANIFEST, WEIGHTS, list_versions, read_manifest, sha256_file, version_path
from metric.encoder import EncoderConfig, build_encoder
from metric.wire import NPY_MEDIA_TYPE, encode_npy
from tests.utils.service import CONFIG, MODEL, images, make_repo, running, settings_for, wait_until


class Bomb:
    marker = ""

    def __reduce__(self) -> tuple[Callable[..., object], tuple[str]]:
        import os

        return (os.system, (f"touch {self.marker}",))


def write_version(repo: Path, weights: bytes, manifest: dict[str, object]) -> int:
    version = max(list_versions(repo, MODEL)) + 1
    folder = version_path(repo, MODEL, version)
    folder.mkdir(parents=True)
    (folder / WEIGHTS).write_bytes(weights)
    (folder / MANIFEST).write_text(json.dumps(manifest))
    return version


def good_parts(repo: Path, tmp: Path, config: EncoderConfig = CONFIG) -> tuple[bytes, dict[str, object]]:
    torch.manual_seed(11)
    path = tmp / "weights.safetensors"
    save_file(build_encoder(config).state_dict(), str(path))
    manifest = read_manifest(version_path(repo, MODEL, 1)).model_dump(mode="json")
    manifest["weights_sha256"] = sha256_file(path)
    return path.read_bytes(), manifest


def truncated(repo: Path, tmp: Path) -> int:
    weights, manifest = good_parts(repo, tmp)
    weights = weights[: len(weights) // 2]
    (tmp / "cut").write_bytes(weights)
    manifest["weights_sha256"] = sha256_file(tmp / "cut")  # so the file itself is what fails
    return write_version(repo, weights, manifest)


def tampered(repo: Path, tmp: Path) -> int:
    weights, manifest = good_parts(repo, tmp)
    flipped = bytearray(weights)
    flipped[-3] ^= 0x40  # one weight changed after the manifest was written
    return write_version(repo, bytes(flipped), manifest)


def wrong_architecture(repo: Path, tmp: Path) -> int:
    # Weights of a wider encoder under the served model's manifest: shapes disagree at load.
    weights, manifest = good_parts(
        repo, tmp, EncoderConfig(image_size=CONFIG.image_size, channels=(16, 16, 16, 16))
    )
    return write_version(repo, weights, manifest)


def unknown_activation(repo: Path, tmp: Path) -> int:
    # Good weights (activations have none) under a manifest asking for a network we do not build.
    weights, manifest = good_parts(repo, tmp)
    manifest["architecture"] = {**manifest["architecture"], "activation": "gelu"}  # type: ignore[dict-item]
    return write_version(repo, weights, manifest)


def pickled(repo: Path, tmp: Path) -> int:
    Bomb.marker = str(tmp / "pickle-was-loaded")
    weights = pickle.dumps({"state_dict": Bomb()})
    (tmp / "p").write_bytes(weights)
    _, manifest = good_parts(repo, tmp)
    manifest["weights_sha256"] = sha256_file(tmp / "p")
    return write_version(repo, weights, manifest)


def test_bad_versions_dropped_while_serving_are_refused(tmp_path: Path) -> None:
    repo = make_repo(tmp_path, versions=1)
    failures: list[str] = []
    versions_seen: set[int] = set()
    stop = threading.Event()
    with running(settings_for(repo, poll_interval_s=0.05)) as server:

        def hammer() -> None:
            with server.client() as client:
                while not stop.is_set():
                    r = client.post(
                        "/v1/embed",
                        content=encode_npy(images(3)),
                        headers={"Content-Type": NPY_MEDIA_TYPE, "Accept": NPY_MEDIA_TYPE},
                    )
                    if r.status_code != 200:
                        failures.append(f"{r.status_code} {r.text[:200]}")
                    else:
                        versions_seen.add(int(r.headers["X-Model-Version"]))
                    ready = client.get("/readyz")
                    if ready.status_code != 200:
                        failures.append(f"readyz {ready.status_code}")

        threads = [threading.Thread(target=hammer) for _ in range(3)]
        for t in threads:
            t.start()
        try:
            with server.client() as client:
                for make in (truncated, tampered, wrong_architecture, unknown_activation, pickled):
                    bad = make(repo, tmp_path)

                    def refusal(bad: int = bad) -> str | None:
                        versions = client.get(f"/v1/models/{MODEL}").json()["versions"]
                        return next((v["refused"] for v in versions if v["version"] == bad), None)

                    wait_until(lambda: refusal() is not None, f"{make.__name__} version {bad} to be refused")
                    assert client.get(f"/v1/models/{MODEL}").json()["active"] == 1, make.__name__
                    # Asking for it by name is refused too, with the reason; nothing switches.
                    r = client.post(
                        f"/v1/models/{MODEL}/activate", json={"version": bad}, headers=server.admin()
                    )
                    assert r.status_code == 409, (make.__name__, r.text)
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=30)
    assert not failures, failures[:5]
    assert versions_seen == {1}
    assert not (tmp_path / "pickle-was-loaded").exists()
