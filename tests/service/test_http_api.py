"""Every HTTP endpoint in both encodings, against the real server and a direct forward pass."""

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np
import pytest

from metric.wire import NPY_MEDIA_TYPE, decode_npy, decode_png, encode_npy, encode_png
from service.app import create_app
from tests.utils.service import (
    MODEL,
    SIZE,
    Server,
    direct_embeddings,
    direct_rewards,
    images,
    make_repo,
    pngs,
    settings_for,
)

NPY = {"Content-Type": NPY_MEDIA_TYPE}


def expected_rewards(
    server: Server, version: int, obs: np.ndarray, goal: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    return direct_rewards(server.settings.repo, version, obs, goal)


def test_health_ready_and_metrics(client: httpx.Client) -> None:
    assert client.get("/healthz").json() == {"status": "alive"}
    ready = client.get("/readyz")
    assert ready.status_code == 200
    assert ready.json() == {"ready": True, "active": {MODEL: 2}}
    client.post("/v1/embed", json={"images": pngs(images(1))})
    text = client.get("/metrics").text
    assert 'dpn_active_version{model="reacher"} 2.0' in text
    assert 'dpn_requests_total{endpoint="/v1/embed",status="200",transport="http"}' in text
    assert "dpn_batch_images_bucket" in text
    assert "dpn_request_latency_seconds_bucket" in text


def test_openapi_lists_every_route(client: httpx.Client) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    for path in (
        "/v1/embed",
        "/v1/reward",
        "/v1/goals",
        "/v1/goals/{goal_id}",
        "/v1/models",
        "/v1/models/{name}",
    ):
        assert path in paths
    assert NPY_MEDIA_TYPE in paths["/v1/embed"]["post"]["requestBody"]["content"]


def test_embed_json_matches_a_direct_forward_pass(server: Server, client: httpx.Client) -> None:
    batch = images(3, seed=1)
    r = client.post("/v1/embed", json={"images": pngs(batch)})
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["model"], body["version"]) == (MODEL, 2)
    assert r.headers["X-Model-Version"] == "2" and r.headers["X-Model-Name"] == MODEL
    np.testing.assert_allclose(
        body["embeddings"], direct_embeddings(server.settings.repo, 2, batch), atol=1e-5
    )


def test_embed_npy_in_and_out(server: Server, client: httpx.Client) -> None:
    batch = images(4, seed=2)
    r = client.post("/v1/embed", content=encode_npy(batch), headers={**NPY, "Accept": NPY_MEDIA_TYPE})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == NPY_MEDIA_TYPE
    assert r.headers["X-Model-Version"] == "2"
    embeddings = decode_npy(r.content)
    assert embeddings.dtype == np.float32 and embeddings.shape == (4, CONFIG_DIM)
    np.testing.assert_allclose(embeddings, direct_embeddings(server.settings.repo, 2, batch), atol=1e-5)
    # npy in, JSON out (no Accept)
    r = client.post("/v1/embed", content=encode_npy(batch), headers=NPY)
    assert r.json()["version"] == 2 and len(r.json()["embeddings"]) == 4


CONFIG_DIM = 16  # 2 * the last conv's 8 channels


def test_pinning_a_loaded_version(server: Server, client: httpx.Client) -> None:
    batch = images(2, seed=3)
    r = client.post(
        "/v1/embed", content=encode_npy(batch), headers=NPY, params={"version": 2, "model": MODEL}
    )
    assert r.json()["version"] == 2
    r = client.post("/v1/embed", json={"images": pngs(batch), "version": 2})
    assert r.headers["X-Model-Version"] == "2"


def test_pinning_a_present_version_loads_it_and_an_absent_one_is_404(
    server: Server, client: httpx.Client
) -> None:
    # Only the newest (2) is loaded at start; a pin to 1, present in the repository, loads it.
    batch = images(1, seed=4)
    r = client.post("/v1/embed", json={"images": pngs(batch), "version": 1})
    assert r.status_code == 200 and r.json()["version"] == 1, r.text
    np.testing.assert_allclose(
        r.json()["embeddings"], direct_embeddings(server.settings.repo, 1, batch), atol=1e-5
    )
    assert client.get("/readyz").json()["active"] == {MODEL: 2}  # loaded, not activated
    r = client.post("/v1/embed", json={"images": pngs(images(1)), "version": 99})
    assert r.status_code == 404 and "no version 99" in r.json()["detail"]
    r = client.post("/v1/embed", json={"images": pngs(images(1)), "model": "nope"})
    assert r.status_code == 404 and "unknown model 'nope'" in r.json()["detail"]


def test_reward_with_a_goal_image_json_and_npy(server: Server, client: httpx.Client) -> None:
    obs, goal = images(5, seed=4), images(1, seed=5)[0]
    want_r, want_d = expected_rewards(server, 2, obs, goal)
    r = client.post("/v1/reward", json={"images": pngs(obs), "goal_image": encode_png(goal)})
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["model"], body["version"]) == (MODEL, 2)
    np.testing.assert_allclose(body["rewards"], want_r, rtol=1e-4)
    np.testing.assert_allclose(body["distances"], want_d, rtol=1e-4)
    assert all(x < 0 for x in body["rewards"])
    r = client.post(
        "/v1/reward",
        content=encode_npy(np.concatenate([obs, goal[None]])),
        params={"goal_in_batch": "true"},
        headers={**NPY, "Accept": NPY_MEDIA_TYPE},
    )
    assert r.status_code == 200, r.text
    assert r.headers["X-Model-Version"] == "2"
    table = decode_npy(r.content)
    assert table.shape == (5, 2)
    np.testing.assert_allclose(table[:, 0], want_r, rtol=1e-4)
    np.testing.assert_allclose(table[:, 1], want_d, rtol=1e-4)


def test_goals_put_get_list_delete_and_reward_by_goal_id(server: Server, client: httpx.Client) -> None:
    goal, obs = images(1, seed=6)[0], images(3, seed=7)
    r = client.put("/v1/goals/reach-left", json={"image": encode_png(goal)})
    assert r.status_code == 200, r.text
    assert r.json()["goal_id"] == "reach-left" and r.json()["height"] == SIZE
    r = client.put("/v1/goals/reach-right", content=encode_npy(images(1, seed=8)[0]), headers=NPY)
    assert r.status_code == 200, r.text
    listed = [g["goal_id"] for g in client.get("/v1/goals").json()["goals"]]
    assert {"reach-left", "reach-right"} <= set(listed)
    got = client.get("/v1/goals/reach-left").json()
    np.testing.assert_array_equal(decode_png(got["image"]), goal)
    raw = client.get("/v1/goals/reach-left", headers={"Accept": NPY_MEDIA_TYPE})
    np.testing.assert_array_equal(decode_npy(raw.content), goal)

    want_r, _ = expected_rewards(server, 2, obs, goal)
    for _ in range(2):  # the second call uses the cached goal embedding
        r = client.post("/v1/reward", json={"images": pngs(obs), "goal_id": "reach-left"})
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(r.json()["rewards"], want_r, rtol=1e-4)
    r = client.post(
        "/v1/reward",
        content=encode_npy(obs),
        params={"goal_id": "reach-left"},
        headers={**NPY, "Accept": NPY_MEDIA_TYPE},
    )
    np.testing.assert_allclose(decode_npy(r.content)[:, 0], want_r, rtol=1e-4)

    # Replacing the image must not reuse the old embedding.
    new_goal = images(1, seed=9)[0]
    client.put("/v1/goals/reach-left", json={"image": encode_png(new_goal)})
    r = client.post("/v1/reward", json={"images": pngs(obs), "goal_id": "reach-left"})
    np.testing.assert_allclose(r.json()["rewards"], expected_rewards(server, 2, obs, new_goal)[0], rtol=1e-4)

    assert client.delete("/v1/goals/reach-right").status_code == 200
    assert client.get("/v1/goals/reach-right").status_code == 404
    assert client.delete("/v1/goals/reach-right").status_code == 404


def test_models_list_and_get(client: httpx.Client) -> None:
    body = client.get("/v1/models").json()
    assert body["default"] == MODEL
    (model,) = body["models"]
    assert model["name"] == MODEL and model["active"] == 2
    by_version = {v["version"]: v for v in model["versions"]}
    assert by_version[2]["loaded"] and by_version[2]["active"] and by_version[2]["present"]
    assert by_version[2]["manifest"]["weights_sha256"]
    # Loaded or not (an earlier test pinned it), a present version shows its manifest.
    assert by_version[1]["present"] and by_version[1]["manifest"]["weights_sha256"]
    assert by_version[1]["manifest"]["weights_sha256"] != by_version[2]["manifest"]["weights_sha256"]
    assert body["max_batch"] == 16
    assert client.get(f"/v1/models/{MODEL}").json() == model
    assert client.get("/v1/models/nope").status_code == 404


@pytest.mark.parametrize(
    "headers",
    [{}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic dGVzdA=="}],
    ids=["none", "wrong", "basic"],
)
def test_activate_without_the_token_is_401(client: httpx.Client, headers: dict[str, str]) -> None:
    r = client.post(f"/v1/models/{MODEL}/activate", json={"version": 1}, headers=headers)
    assert r.status_code == 401
    assert r.headers["WWW-Authenticate"] == "Bearer"
    assert client.get(f"/v1/models/{MODEL}").json()["active"] == 2


def test_activate_and_roll_back(server: Server, client: httpx.Client) -> None:
    batch = images(2, seed=10)
    r = client.post(f"/v1/models/{MODEL}/activate", json={"version": 1}, headers=server.admin())
    assert r.status_code == 200, r.text
    assert r.json()["active"] == 1
    r = client.post("/v1/embed", json={"images": pngs(batch)})
    assert r.json()["version"] == 1
    np.testing.assert_allclose(
        r.json()["embeddings"], direct_embeddings(server.settings.repo, 1, batch), atol=1e-5
    )
    # Both stay loaded (keep_versions=2): pinning the previous one works, and so does rollback.
    assert client.post("/v1/embed", json={"images": pngs(batch), "version": 2}).json()["version"] == 2
    r = client.post(f"/v1/models/{MODEL}/activate", json={"version": 2}, headers=server.admin())
    assert r.json()["active"] == 2
    assert client.get("/readyz").json()["active"] == {MODEL: 2}
    assert (
        client.post(f"/v1/models/{MODEL}/activate", json={"version": 7}, headers=server.admin()).status_code
        == 404
    )


@pytest.mark.parametrize(
    ("path", "method", "allowed"),
    [
        ("/v1/goals/some-goal", "POST", {"GET", "PUT", "DELETE"}),
        ("/v1/goals/some-goal", "PATCH", {"GET", "PUT", "DELETE"}),
        ("/v1/goals", "DELETE", {"GET"}),
        (f"/v1/models/{MODEL}/activate", "GET", {"POST"}),
        ("/v1/reward", "PUT", {"POST"}),
    ],
)
def test_405_allows_every_method_of_the_path(
    client: httpx.Client, path: str, method: str, allowed: set[str]
) -> None:
    """Starlette named only the first matching route's methods: `Allow: PUT` on /v1/goals/{id}."""
    r = client.request(method, path)
    assert r.status_code == 405, r.text
    assert {m.strip() for m in r.headers["Allow"].split(",")} == allowed
    assert method in r.json()["detail"]


def test_openapi_states_the_rules(server: Server, client: httpx.Client) -> None:
    spec = client.get("/openapi.json").json()
    goal_id = next(
        p for p in spec["paths"]["/v1/goals/{goal_id}"]["get"]["parameters"] if p["name"] == "goal_id"
    )
    rule = {"pattern": "^[A-Za-z0-9][A-Za-z0-9._:-]{0,127}$", "maxLength": 128}
    assert rule.items() <= goal_id["schema"].items()
    reward = spec["paths"]["/v1/reward"]["post"]
    body = reward["requestBody"]["content"]["application/json"]["schema"]["properties"]
    assert rule.items() <= body["goal_id"]["anyOf"][0].items()
    query = {p["name"]: p["schema"] for p in reward["parameters"]}
    assert rule.items() <= query["goal_id"]["anyOf"][0].items()
    assert query["version"]["anyOf"][0] == {"type": "integer", "minimum": 1}
    # Base64 PNGs are strings of format byte; a JSON batch holds at most max_batch of them.
    assert body["images"]["items"]["format"] == "byte" and body["goal_image"]["anyOf"][0]["format"] == "byte"
    assert body["images"]["maxItems"] == server.settings.max_batch
    assert body["reward_transform"]["anyOf"][0]["enum"] == ["neg-distance", "paper"]
    assert spec["components"]["securitySchemes"]["HTTPBearer"] == {
        "type": "http",
        "scheme": "bearer",
        "description": "the server's DPN_ADMIN_TOKEN",
    }
    activate = spec["paths"]["/v1/models/{name}/activate"]["post"]
    assert activate["security"] == [{"HTTPBearer": []}] and "401" in activate["responses"]
    # This server does not set admin_goal_writes: a token is accepted on goal writes, not required.
    for method in ("put", "delete"):
        operation = spec["paths"]["/v1/goals/{goal_id}"][method]
        assert operation["security"] == [{"HTTPBearer": []}, {}] and "401" in operation["responses"]
    assert "security" not in spec["paths"]["/v1/goals/{goal_id}"]["get"]
    assert (
        "415" in reward["responses"] and "415" not in spec["paths"]["/v1/models/{name}"]["get"]["responses"]
    )


def test_openapi_requires_the_token_on_goal_writes_where_the_server_does(tmp_path: Path) -> None:
    app = create_app(settings_for(make_repo(tmp_path, versions=1), admin_goal_writes=True))
    for method in ("put", "delete"):
        assert app.openapi()["paths"]["/v1/goals/{goal_id}"][method]["security"] == [{"HTTPBearer": []}]
