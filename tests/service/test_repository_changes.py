"""What ops do to the repository by hand: remove a version after a rollback, copy one in with cp."""

from __future__ import annotations

import shutil
from pathlib import Path

from metric.checkpoint import MANIFEST, WEIGHTS, list_versions, version_path
from metric.wire import NPY_MEDIA_TYPE, decode_npy, encode_npy
from tests.utils.service import (
    MODEL,
    add_version,
    direct_embeddings,
    images,
    make_repo,
    running,
    settings_for,
    wait_until,
)

NPY = {"Content-Type": NPY_MEDIA_TYPE, "Accept": NPY_MEDIA_TYPE}


def test_a_removed_version_is_forgotten_and_its_number_never_reused(tmp_path: Path) -> None:
    repo = make_repo(tmp_path, versions=2)
    batch = images(2)
    with running(settings_for(repo, poll_interval_s=0.05)) as server, server.client() as client:
        admin = server.admin()
        assert (
            client.post(f"/v1/models/{MODEL}/activate", json={"version": 1}, headers=admin).status_code == 200
        )
        # deploy.md's rollback: move the bad version out; the poller must forget it, loaded or not.
        version_path(repo, MODEL, 2).rename(repo / MODEL / ".bad-2")

        def present_2() -> bool:
            return any(v["version"] == 2 for v in client.get(f"/v1/models/{MODEL}").json()["versions"])

        wait_until(lambda: not present_2(), "removed version 2 to be forgotten")
        r = client.post(f"/v1/models/{MODEL}/activate", json={"version": 2}, headers=admin)
        assert r.status_code == 404, r.text
        assert client.post("/v1/embed?version=2", content=encode_npy(batch), headers=NPY).status_code == 404
        # The next training run gets a new number, and the poller activates it with its own weights.
        assert add_version(repo, seed=9) == 3
        wait_until(lambda: client.get("/readyz").json()["active"] == {MODEL: 3}, "version 3 to activate")
        r = client.post("/v1/embed", content=encode_npy(batch), headers=NPY)
        assert r.headers["X-Model-Version"] == "3"
        np_reply = decode_npy(r.content)
        expected = direct_embeddings(repo, 3, batch)
        assert abs(np_reply - expected).max() < 1e-4


def test_a_version_refused_while_being_copied_is_loaded_once_the_copy_ends(tmp_path: Path) -> None:
    repo = make_repo(tmp_path, versions=1)
    # The copy's manifest must say version 2, the folder it goes into (load_version refuses others).
    add_version(tmp_path / "elsewhere", seed=4)
    source = add_version(tmp_path / "elsewhere", seed=5)
    src = version_path(tmp_path / "elsewhere", MODEL, source)
    assert source == 2
    with running(settings_for(repo, poll_interval_s=0.05)) as server, server.client() as client:
        # `cp -r` as a user types it, caught half-way: the manifest is there, the weights not yet.
        target = version_path(repo, MODEL, 2)
        target.mkdir()
        shutil.copy(src / MANIFEST, target / MANIFEST)

        def refused() -> str | None:
            versions = client.get(f"/v1/models/{MODEL}").json()["versions"]
            return next((v["refused"] for v in versions if v["version"] == 2), None)

        wait_until(lambda: refused() is not None, "the half-copied version to be refused")
        assert client.get("/readyz").json()["active"] == {MODEL: 1}
        shutil.copy(src / WEIGHTS, target / WEIGHTS)  # the copy ends
        wait_until(lambda: client.get("/readyz").json()["active"] == {MODEL: 2}, "version 2 to activate")
        assert refused() is None
    assert list_versions(repo, MODEL) == [1, 2]
