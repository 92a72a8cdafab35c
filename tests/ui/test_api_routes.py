"""The API routes under the console, over plain HTTP: POST /v1/points and GET /v1/frames (values and
validation: a 4xx naming the field), the /ui headers, and --no-ui."""

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
import tyro

from metric.checkpoint import load_version, version_path
from metric.wire import decode_png
from service.errors import ServiceError
from service.frames import FrameSource, Split, held_out_episodes
from service.settings import Settings
from service.ui.pages import CSP
from sim.dataset import Dataset
from tests.ui.conftest import SPLIT, WEIGHTS, scenes
from tests.utils.service import MODEL, Server, images, make_repo, pngs, running, settings_for


@pytest.fixture()
def client(server: Server) -> httpx.Client:
    with server.client() as c:
        yield c


def soft_argmax_points(repo: Path, name: str, version: int, batch: np.ndarray) -> np.ndarray:
    """The reference: the encoder's own feature points, [N, C, 2], before any weights."""
    encoder = load_version(version_path(repo, name, version)).encoder
    with torch.inference_mode():
        points = encoder.softargmax(encoder.feature_maps(torch.from_numpy(batch.copy())))
    return points.view(len(batch), -1, 2).numpy()


def test_points_are_the_encoders_feature_points(client: httpx.Client, repo: Path) -> None:
    batch = scenes(3, 7)
    r = client.post("/v1/points", json={"images": pngs(batch), "model": MODEL, "version": 1})
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["model"], body["version"], body["feature_points"], body["weights"]) == (MODEL, 1, True, None)
    assert "8 feature points" in body["shown"]
    np.testing.assert_allclose(np.array(body["points"]), soft_argmax_points(repo, MODEL, 1, batch), atol=1e-5)


def test_weighted_points_come_back_unweighted_with_their_weights(client: httpx.Client, repo: Path) -> None:
    batch = scenes(2, 8)
    body = client.post("/v1/points", json={"images": pngs(batch), "model": "weighted"}).json()
    assert body["weights"] == list(WEIGHTS)
    expected = soft_argmax_points(repo, "weighted", 1, batch)
    for row, reference in zip(body["points"], expected, strict=True):
        assert row[0] is None  # weight 0: no position can be read back, and none matters
        np.testing.assert_allclose(np.array(row[1:]), reference[1:], atol=1e-5)


def test_encoders_without_points_say_what_they_are(client: httpx.Client) -> None:
    body = client.post("/v1/points", json={"images": pngs(images(1)), "model": "pixels"}).json()
    assert (body["feature_points"], body["points"], body["weights"]) == (False, None, None)
    assert "pixel" in body["shown"] and "no feature points" in body["shown"]
    r = client.post("/v1/points", json={"images": pngs(images(1, size=16)), "model": "pixels"})
    assert r.status_code == 400 and "16x16" in r.json()["detail"]


@pytest.mark.parametrize(
    ("body", "status", "named"),
    [
        ({}, 422, "field 'images'"),
        ({"images": []}, 422, "field 'images'"),
        ({"images": ["@@"]}, 400, "images[0]"),
        ({"images": "x"}, 422, "field 'images'"),
        ({"images": pngs(images(1)), "version": "1"}, 422, "field 'version'"),
        ({"images": pngs(images(1)), "version": 0}, 422, "field 'version'"),
        ({"images": pngs(images(1)), "model": "nope"}, 404, "'nope'"),
        ({"images": pngs(images(1)), "version": 99}, 404, "99"),
        ({"images": pngs(images(1, size=16))}, 400, "images are 16x16"),
        ({"images": pngs(images(1)), "colour": 1}, 422, "field 'colour'"),
        ({"images": pngs(images(17))}, 413, "max_batch 16"),
    ],
)
def test_points_validation(client: httpx.Client, body: dict, status: int, named: str) -> None:
    r = client.post("/v1/points", json=body)
    assert r.status_code == status, r.text
    assert named in r.json()["detail"]


def test_points_take_json_only(client: httpx.Client) -> None:
    r = client.post("/v1/points", content=b"\x93NUMPY", headers={"Content-Type": "application/x-npy"})
    assert r.status_code == 415 and "application/json" in r.json()["detail"]
    r = client.post("/v1/points", content=b"{}")
    assert r.status_code == 415 and "Content-Type" in r.json()["detail"]


def test_held_out_split_is_the_trainers(dataset: Dataset) -> None:
    for fraction, seed in ((0.34, 3), (0.1, 0), (0.5, 1)):
        assert list(held_out_episodes(6, Split(fraction, seed, True))) == list(
            dataset.split(fraction, seed)[1]
        )


def test_frames_follow_the_versions_split(client: httpx.Client, dataset: Dataset) -> None:
    listed = client.get("/v1/frames", params={"model": MODEL}).json()  # version 2: split in its manifest
    held_out = list(dataset.split(SPLIT["val_fraction"], SPLIT["split_seed"])[1])
    assert listed["split"] == {**SPLIT, "from_manifest": True}
    assert (listed["episodes"], listed["count"], listed["frames_per_episode"]) == (held_out, 8, 4)
    assert (listed["trained_on"], listed["fingerprint"], listed["image_size"]) == (
        True,
        dataset.fingerprint,
        32,
    )
    old = client.get("/v1/frames", params={"model": MODEL, "version": 1}).json()
    assert old["split"]["from_manifest"] is False and old["trained_on"] is None
    assert old["episodes"] == list(dataset.split(0.1, 0)[1])
    episodes = dataset.load()["images"]
    frame = client.get("/v1/frames/5", params={"model": MODEL}).json()
    assert (frame["index"], frame["episode"], frame["step"]) == (5, held_out[1], 1)
    np.testing.assert_array_equal(decode_png(frame["image"]), episodes[held_out[1], 1])


@pytest.mark.parametrize(
    ("path", "params", "status", "named"),
    [
        ("/v1/frames/8", {}, 404, "frame index 8"),
        ("/v1/frames/x", {}, 422, "path parameter 'index'"),
        ("/v1/frames/-1", {}, 422, "path parameter 'index'"),
        ("/v1/frames", {"version": "01"}, 422, "query parameter 'version'"),
        ("/v1/frames", {"model": "nope"}, 404, "'nope'"),
        ("/v1/frames/0", {"version": "7"}, 404, "7"),
    ],
)
def test_frames_validation(client: httpx.Client, path: str, params: dict, status: int, named: str) -> None:
    r = client.get(path, params=params)
    assert r.status_code == status, r.text
    assert named in r.json()["detail"]


def test_a_folder_that_is_no_dataset_is_named(tmp_path: Path) -> None:
    with pytest.raises(ServiceError) as caught:
        FrameSource(tmp_path).meta()
    assert caught.value.status == 409 and f"--inspect-data {tmp_path}" in str(caught.value)


def test_console_pages_carry_the_csp(client: httpx.Client) -> None:
    for path in ("/ui/models", "/ui/goals", "/ui/load", "/ui/inspect", "/ui/static/console.js", "/ui/nope"):
        r = client.get(path)
        assert r.headers["content-security-policy"] == CSP, path
        assert r.headers["x-content-type-options"] == "nosniff"
    assert "script-src 'self'" in CSP and "unsafe-inline" not in CSP
    assert client.get("/ui/nope").status_code == 404
    page = client.get("/ui/models").text
    assert "<script>" not in page and " on" not in page.split("<body")[1].split(">")[0]  # no inline script
    assert client.get("/ui", follow_redirects=False).headers["location"] == "/ui/models"


def test_openapi_documents_the_new_routes(client: httpx.Client) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    assert {"/v1/points", "/v1/frames", "/v1/frames/{index}"} <= set(paths)
    assert not [p for p in paths if p.startswith("/ui")]


def test_no_ui_turns_the_console_off(tmp_path: Path) -> None:
    settings = tyro.cli(Settings, default=Settings(), args=["--no-ui", "--inspect-data", str(tmp_path)])
    assert settings.ui is False and settings.inspect_data == tmp_path
    with running(settings_for(make_repo(tmp_path, versions=1), ui=False)) as server, server.client() as c:
        for path in ("/ui", "/ui/models", "/ui/static/console.js"):
            assert c.get(path).status_code == 404, path
        assert c.get("/v1/models").status_code == 200
        for path in ("/v1/frames", "/v1/frames/0"):
            r = c.get(path)
            assert r.status_code == 404 and "--inspect-data" in r.json()["detail"]
        # Without a dataset the frame routes are not offered (nor fuzzed by schemathesis).
        paths = c.get("/openapi.json").json()["paths"]
        assert "/v1/points" in paths and not [p for p in paths if p.startswith("/v1/frames")]


def test_the_new_routes_have_their_own_metrics_labels_and_bounds() -> None:
    from service.api.openapi import BATCHES
    from service.middleware import INFERENCE_PATHS, endpoint_label

    assert endpoint_label("/v1/points") == "/v1/points"
    assert endpoint_label("/v1/frames") == "/v1/frames"
    assert endpoint_label("/v1/frames/12") == "/v1/frames/{index}"
    assert endpoint_label("/ui/models") == endpoint_label("/ui/static/console.js") == "/ui"
    assert endpoint_label("/v1/nothing") == "unmatched"
    assert "/v1/points" in INFERENCE_PATHS and "/v1/points" in BATCHES
