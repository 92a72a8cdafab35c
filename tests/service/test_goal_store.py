"""Goals live in SQLite: they survive a restart, and each version embeds them once."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np

from metric.wire import decode_png, encode_png
from service.app import build_service
from service.goals import SCHEMA, GoalStore
from tests.utils.service import TOKEN, images, make_repo, pngs, running, settings_for


def test_goals_survive_a_restart(tmp_path: Path) -> None:
    repo = make_repo(tmp_path, versions=1)
    goal = images(1, seed=50)[0]
    settings = settings_for(repo)
    with running(settings) as server, server.client() as client:
        assert client.put("/v1/goals/kept", json={"image": encode_png(goal)}).status_code == 200
        assert client.put("/v1/goals/dropped", json={"image": encode_png(goal)}).status_code == 200
        assert client.delete("/v1/goals/dropped").status_code == 200
        before = client.post("/v1/reward", json={"images": pngs(images(2)), "goal_id": "kept"}).json()
    with running(settings_for(repo, goals_db=settings.goals_db)) as server, server.client() as client:
        assert [g["goal_id"] for g in client.get("/v1/goals").json()["goals"]] == ["kept"]
        np.testing.assert_array_equal(decode_png(client.get("/v1/goals/kept").json()["image"]), goal)
        service = server.app.state.service
        # Embedded while the version loaded, before it became active: the first reward is a cache hit.
        active = service.registry.state("reacher").active
        assert active.goal_embedding(service.goals.get("kept")) is not None
        after = client.post("/v1/reward", json={"images": pngs(images(2)), "goal_id": "kept"}).json()
        np.testing.assert_allclose(after["rewards"], before["rewards"], rtol=1e-5)


def test_goal_writes_can_require_the_admin_token(tmp_path: Path) -> None:
    repo = make_repo(tmp_path, versions=1)
    with running(settings_for(repo, admin_goal_writes=True)) as server, server.client() as client:
        body = {"image": encode_png(images(1)[0])}
        assert client.put("/v1/goals/g", json=body).status_code == 401
        assert (
            client.put("/v1/goals/g", json=body, headers={"Authorization": f"Bearer {TOKEN}"}).status_code
            == 200
        )
        assert client.delete("/v1/goals/g").status_code == 401
        assert client.get("/v1/goals/g").status_code == 200  # reads stay open


def test_store_revisions_grow_across_reopen(tmp_path: Path) -> None:
    store = GoalStore(tmp_path / "g.sqlite")
    first = store.put("a", images(1)[0])
    store.close()
    store = GoalStore(tmp_path / "g.sqlite")
    second = store.put("a", images(1, seed=1)[0])
    assert second.revision > first.revision
    assert len(store) == 1
    store.close()


def test_replicas_sharing_the_file_see_each_others_puts_replaces_and_deletes(tmp_path: Path) -> None:
    a, b = GoalStore(tmp_path / "g.sqlite"), GoalStore(tmp_path / "g.sqlite")
    try:
        first = a.put("g", images(1, seed=1)[0])
        assert b.get("g") is not None and b.get("g").revision == first.revision  # type: ignore[union-attr]
        replaced = a.put("g", images(1, seed=2)[0])
        np.testing.assert_array_equal(b.get("g").image, images(1, seed=2)[0])  # type: ignore[union-attr]
        from_b = b.put("h", images(1, seed=3)[0])
        assert len({first.revision, replaced.revision, from_b.revision}) == 3
        assert [g.goal_id for g in a.all()] == ["g", "h"]
        assert a.delete("g") and b.get("g") is None
        # Put again after a delete: a revision no replica can hold a cached embedding for.
        again = b.put("g", images(1, seed=4)[0])
        assert again.revision > max(first.revision, replaced.revision, from_b.revision)
        assert a.get("g").revision == again.revision  # type: ignore[union-attr]
    finally:
        a.close()
        b.close()


def test_a_goals_file_from_before_the_revision_counter_keeps_its_revisions_growing(tmp_path: Path) -> None:
    path = tmp_path / "old.sqlite"
    with sqlite3.connect(path) as db:  # the schema as it was, with a goal at revision 5
        db.execute(SCHEMA)
        image = images(1)[0]
        db.execute("INSERT INTO goals VALUES ('g', 32, 32, ?, 5, 'then')", (image.tobytes(),))
    store = GoalStore(path)
    try:
        assert store.get("g").revision == 5  # type: ignore[union-attr]
        assert store.put("h", images(1, seed=1)[0]).revision == 6
    finally:
        store.close()


def test_without_a_configured_token_admin_calls_are_refused(tmp_path: Path) -> None:
    repo = make_repo(tmp_path, versions=1)
    with running(settings_for(repo, admin_token=None)) as server, server.client() as client:
        r = client.post(
            "/v1/models/reacher/activate", json={"version": 1}, headers={"Authorization": "Bearer x"}
        )
        assert r.status_code == 401 and "DPN_ADMIN_TOKEN" in r.json()["detail"]


def test_dpn_goals_counts_the_shared_file_and_survives_its_closing(tmp_path: Path) -> None:
    settings = settings_for(make_repo(tmp_path, versions=1))
    service, _ = build_service(settings)
    replica = GoalStore(settings.goals_db)  # another replica on the same file
    replica.put("theirs", images(1, seed=51)[0])
    assert b"dpn_goals 1.0" in service.metrics.render()
    service.goals.close()  # as at shutdown: a scrape still answers
    assert b"dpn_goals NaN" in service.metrics.render()
    replica.close()
