"""Every kind of bad input gets a 4xx whose message names the problem, and the server keeps serving."""

from __future__ import annotations

import base64
import io
import pickle
import struct
import zlib

import httpx
import numpy as np
import pytest
from PIL import Image

from metric.wire import NPY_MEDIA_TYPE, encode_npy, encode_png
from tests.utils.service import MODEL, SIZE, Server, images, pngs

NPY = {"Content-Type": NPY_MEDIA_TYPE}


def png_of(mode: str, size: int = SIZE) -> str:
    buffer = io.BytesIO()
    Image.new(mode, (size, size)).save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode()


def png16_rgb(size: int = SIZE) -> str:
    """A 16-bit truecolour PNG, written by hand: Pillow reads it as mode "RGB" but cannot write it."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    rows = b"".join(b"\0" + b"\xab\xcd" * 3 * size for _ in range(size))  # filter 0 + RGB16 pixels
    ihdr = struct.pack(">IIBBBBB", size, size, 16, 2, 0, 0, 0)
    png = (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(rows))
        + chunk(b"IEND", b"")
    )
    return base64.b64encode(png).decode()


def npy_with_header(header: bytes) -> bytes:
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header


def npy_bytes(array: np.ndarray, allow_pickle: bool = False) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=allow_pickle)
    return buffer.getvalue()


JSON_CASES = {
    "wrong image size": ({"images": pngs(images(2, size=16))}, 400, "16x16 but model 'reacher'"),
    "mixed sizes": ({"images": [*pngs(images(1)), *pngs(images(1, size=24))]}, 400, "images[1] is 24x24"),
    "not base64": ({"images": ["not*base64!"]}, 400, "images[0] is not valid base64"),
    "undecodable png": (
        {"images": [base64.b64encode(b"GIF89a not a png").decode()]},
        400,
        "images[0] is not a decodable PNG",
    ),
    "grey png": ({"images": [png_of("L")]}, 400, "8-bit RGB PNG, got mode 'L'"),
    "rgba png": ({"images": [png_of("RGBA")]}, 400, "got mode 'RGBA'"),
    "16-bit rgb png": ({"images": [png16_rgb()]}, 400, "8-bit RGB PNG, got mode 'RGB' at bit depth 16"),
    "no images": ({"images": []}, 422, "'images'"),
    "missing images": ({}, 422, "field 'images'"),
    "images not strings": ({"images": [1, 2]}, 422, "images.0"),
    "unknown field": ({"images": pngs(images(1)), "imgs": []}, 422, "'imgs'"),
    "version NaN": ({"images": pngs(images(1)), "version": float("nan")}, 422, "'version'"),
    "version zero": ({"images": pngs(images(1)), "version": 0}, 422, "'version'"),
    "over max_batch": ({"images": pngs(images(17))}, 413, "17 images is over max_batch 16"),
}


@pytest.mark.parametrize("case", list(JSON_CASES))
def test_bad_json_embed(client: httpx.Client, case: str) -> None:
    body, status, message = JSON_CASES[case]
    # NaN is not JSON; Python's json writes it anyway, as some clients do.
    r = client.post("/v1/embed", content=httpx_json(body), headers={"Content-Type": "application/json"})
    assert r.status_code == status, r.text
    assert message in r.json()["detail"], r.json()["detail"]


def httpx_json(body: object) -> bytes:
    import json

    return json.dumps(body).encode()


NPY_CASES = {
    "float32 with NaN": (
        npy_bytes(np.full((1, SIZE, SIZE, 3), np.nan, np.float32)),
        400,
        "images must be uint8, got float32",
    ),
    "no channel axis": (
        encode_npy(np.zeros((2, SIZE, SIZE), np.uint8)),
        400,
        "[N, H, W, 3], got [2, 32, 32]",
    ),
    "four channels": (
        encode_npy(np.zeros((1, SIZE, SIZE, 4), np.uint8)),
        400,
        "[N, H, W, 3], got [1, 32, 32, 4]",
    ),
    "wrong size": (encode_npy(np.zeros((1, 8, 8, 3), np.uint8)), 400, "8x8 but model 'reacher'"),
    "empty batch": (encode_npy(np.zeros((0, SIZE, SIZE, 3), np.uint8)), 400, "at least one image"),
    "truncated data": (encode_npy(images(2))[:-100], 400, "needs 6144"),
    "not npy": (b"hello world, not an array", 400, "must start with the bytes"),
    "pickled object array": (
        npy_bytes(np.array([{"x": 1}], dtype=object), allow_pickle=True),
        400,
        "'|O' is not accepted",
    ),
    "header with a list as a key": (npy_with_header(b"{[]: 1}"), 400, "not a Python literal dict"),
    "raw pickle": (pickle.dumps(np.zeros(3)), 400, "must start with the bytes"),
    "fortran order": (npy_bytes(np.asfortranarray(images(2))), 400, "fortran_order must be False"),
    "big endian": (npy_bytes(np.zeros((1, 2), ">f4")), 400, "'>f4' is not accepted"),
    "over max_batch": (encode_npy(images(17)), 413, "over max_batch 16"),
}


@pytest.mark.parametrize("case", list(NPY_CASES))
def test_bad_npy_embed(client: httpx.Client, case: str) -> None:
    body, status, message = NPY_CASES[case]
    r = client.post("/v1/embed", content=body, headers=NPY)
    assert r.status_code == status, r.text
    assert message in r.json()["detail"], r.json()["detail"]


def test_body_over_max_body_bytes_is_413(client: httpx.Client) -> None:
    body = encode_npy(np.zeros((30, SIZE * 2, SIZE * 2, 3), np.uint8))  # ~370 kB > 256 KiB
    r = client.post("/v1/embed", content=body, headers=NPY)
    assert r.status_code == 413
    assert "max_body_bytes" in r.json()["detail"]

    def chunks() -> object:  # no Content-Length: the limit is enforced while reading
        for _ in range(40):
            yield b"\0" * 10_000

    r = client.post("/v1/embed", content=chunks(), headers=NPY)  # type: ignore[arg-type]
    assert r.status_code == 413


def test_unsupported_content_type_is_415(client: httpx.Client) -> None:
    r = client.post("/v1/embed", content=b"x", headers={"Content-Type": "text/plain"})
    assert r.status_code == 415 and "application/x-npy" in r.json()["detail"]


def test_malformed_json_is_422(client: httpx.Client) -> None:
    r = client.post("/v1/embed", content=b"{not json", headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and "json" in r.json()["detail"].lower()


REWARD_CASES = {
    "unknown goal": ({"goal_id": "nowhere"}, 404, "unknown goal_id 'nowhere'"),
    "no goal": ({}, 400, "exactly one of goal_id and goal_image"),
    "both goals": ({"goal_id": "g", "goal_image": encode_png(images(1)[0])}, 400, "exactly one"),
    "goal image wrong size": ({"goal_image": encode_png(images(1, size=16)[0])}, 400, "goal_image are 16x16"),
    "goal image not png": ({"goal_image": "AAAA"}, 400, "goal_image is not a decodable PNG"),
}


@pytest.mark.parametrize("case", list(REWARD_CASES))
def test_bad_reward(client: httpx.Client, case: str) -> None:
    extra, status, message = REWARD_CASES[case]
    r = client.post("/v1/reward", json={"images": pngs(images(2)), **extra})
    assert r.status_code == status, r.text
    assert message in r.json()["detail"], r.json()["detail"]


def test_bad_binary_reward(client: httpx.Client) -> None:
    r = client.post(
        "/v1/reward", content=encode_npy(images(1)), params={"goal_in_batch": "true"}, headers=NPY
    )
    assert r.status_code == 400 and "goal_in_batch needs" in r.json()["detail"]
    r = client.post("/v1/reward", content=encode_npy(images(2)), params={"goal_id": "missing"}, headers=NPY)
    assert r.status_code == 404 and "'missing'" in r.json()["detail"]
    r = client.post("/v1/reward", content=encode_npy(images(2)), params={"version": "two"}, headers=NPY)
    assert r.status_code == 422


def test_bad_goals(client: httpx.Client) -> None:
    r = client.put("/v1/goals/bad id!", json={"image": encode_png(images(1)[0])})
    assert r.status_code == 400 and "goal_id 'bad id!' is invalid" in r.json()["detail"]
    r = client.put("/v1/goals/small", json={"image": encode_png(images(1, size=16)[0])})
    assert r.status_code == 400 and "16x16" in r.json()["detail"]
    r = client.put("/v1/goals/flt", content=npy_bytes(np.zeros((SIZE, SIZE, 3), np.float32)), headers=NPY)
    assert r.status_code == 400 and "uint8" in r.json()["detail"]
    r = client.put("/v1/goals/nobody", json={})
    assert r.status_code == 422 and "'image'" in r.json()["detail"]
    assert client.get("/v1/goals/never-put").status_code == 404


def test_bad_activation(server: object, client: httpx.Client) -> None:
    headers = {"Authorization": "Bearer test-admin-token"}
    r = client.post("/v1/models/reacher/activate", json={"version": "x"}, headers=headers)
    assert r.status_code == 422
    r = client.post("/v1/models/other/activate", json={"version": 1}, headers=headers)
    assert r.status_code == 404


def test_still_serving_after_all_that(client: httpx.Client) -> None:
    r = client.post("/v1/embed", json={"images": pngs(images(1))})
    assert r.status_code == 200
    assert client.get("/readyz").status_code == 200
    assert 'status="500"' not in client.get("/metrics").text


PARAMETER_CASES = {
    "version not an int": ("/v1/embed?version=abc", {}, "query parameter 'version'"),
    "version below 1": ("/v1/embed?version=0", {}, "query parameter 'version'"),
    "goal_in_batch not a bool": ("/v1/reward?goal_in_batch=maybe", {}, "query parameter 'goal_in_batch'"),
    "activate version not an int": (f"/v1/models/{MODEL}/activate", {"version": "x"}, "field 'version'"),
}


@pytest.mark.parametrize("case", list(PARAMETER_CASES))
def test_bad_parameters_get_one_message_naming_them(server: Server, case: str) -> None:
    """Query parameters and the activate body fail in FastAPI's own validation: same error shape."""
    path, body, message = PARAMETER_CASES[case]
    with server.client() as client:
        if body:
            r = client.post(path, json=body, headers=server.admin())
        else:
            r = client.post(path, content=encode_npy(images(1)), headers=NPY)
    assert r.status_code == 422, r.text
    assert isinstance(r.json()["detail"], str) and message in r.json()["detail"], r.json()


BAD_GOAL_IDS = {
    "path traversal": "../../etc/passwd",
    "SQL": "x' OR '1'='1",
    "a newline after a good id": "good\n",
    "200k characters": "g" * 200_000,
}


@pytest.mark.parametrize("case", list(BAD_GOAL_IDS))
def test_a_reward_goal_id_breaking_the_rule_is_a_bounded_400(client: httpx.Client, case: str) -> None:
    """The id rule first (wire.md's 400), not a lookup whose 404 quoted the id twice."""
    goal_id = BAD_GOAL_IDS[case]
    r = client.post("/v1/reward", json={"images": pngs(images(1)), "goal_id": goal_id})
    assert r.status_code == 400 and "is invalid" in r.json()["detail"], r.text[:300]
    assert len(r.content) < 500, len(r.content)
    if len(goal_id) < 5000:  # a URL is no place for 200 kB: the server's HTTP parser refuses it first
        r = client.post("/v1/reward", content=encode_npy(images(1)), params={"goal_id": goal_id}, headers=NPY)
        assert r.status_code == 400 and "is invalid" in r.json()["detail"], r.text[:300]


def test_client_values_are_quoted_cut_short(client: httpx.Client) -> None:
    long = "m" * 100_000
    replies = {
        "model name": client.post("/v1/embed", json={"images": pngs(images(1)), "model": long}),
        "model path": client.get(f"/v1/models/{long[:8000]}"),
        "unknown field": client.post("/v1/embed", json={"images": pngs(images(1)), long: 1}),
        "content type": client.post(
            "/v1/embed", content=b"x", headers={"Content-Type": f"text/{long[:6000]}"}
        ),
        "goal id of a goal": client.get(f"/v1/goals/{long[:8000]}"),
    }
    for what, r in replies.items():
        assert 400 <= r.status_code < 500, (what, r.status_code)
        assert len(r.content) < 500, (what, len(r.content), r.text[:200])
        assert "characters)" in r.json()["detail"], (what, r.text[:200])


@pytest.mark.parametrize(
    "request_line",
    [
        ("POST", "/v1/embed"),
        ("POST", "/v1/reward"),
        ("PUT", "/v1/goals/no-type"),
        ("POST", "/v1/models/reacher/activate"),
    ],
)
def test_a_body_without_content_type_is_415(server: Server, request_line: tuple[str, str]) -> None:
    """wire.md promises 415 for a body of no declared type, rather than guessing it is JSON."""
    method, path = request_line
    with server.client() as client:
        request = client.build_request(method, path, content=b'{"version": 1}', headers=server.admin())
        assert "content-type" not in request.headers  # httpx sets none for raw bytes
        r = client.send(request)
    assert r.status_code == 415, r.text
    assert "application/json" in r.json()["detail"]
    if "activate" not in path:
        assert NPY_MEDIA_TYPE in r.json()["detail"]


VERSIONS: dict[str, tuple[dict[str, object], str | None]] = {
    "a string": ({"version": "1"}, None),
    "a leading zero": ({"version": "01"}, None),
    "a boolean": ({"version": True}, None),
    "a fraction": ({"version": 1.5}, None),
    "query with a leading zero": ({}, "01"),
    "query as a float": ({}, "1.0"),
    "query with a sign": ({}, "+1"),
}


@pytest.mark.parametrize("case", list(VERSIONS))
def test_a_version_of_the_wrong_type_is_422(client: httpx.Client, case: str) -> None:
    """One rule over HTTP and Zenoh: a JSON number without a fraction; in a query, plain digits."""
    fields, query = VERSIONS[case]
    if query is None:
        r = client.post("/v1/embed", json={"images": pngs(images(1)), **fields})
    else:
        r = client.post("/v1/embed", content=encode_npy(images(1)), params={"version": query}, headers=NPY)
    assert r.status_code == 422, r.text
    assert "'version'" in r.json()["detail"], r.json()


def test_a_version_of_the_wrong_type_is_422_in_activate(server: Server, client: httpx.Client) -> None:
    for value in ("2", True, 1.5):
        r = client.post(f"/v1/models/{MODEL}/activate", json={"version": value}, headers=server.admin())
        assert r.status_code == 422 and "'version'" in r.json()["detail"], r.text
    assert client.get("/readyz").json()["active"] == {MODEL: 2}


def test_a_whole_number_written_with_a_fraction_is_that_version(client: httpx.Client) -> None:
    """JSON has one number type (JSON Schema's integer includes 1.0): 1.0 pins version 1, as over Zenoh."""
    r = client.post("/v1/embed", json={"images": pngs(images(1)), "version": 1.0})
    assert r.status_code == 200 and r.json()["version"] == 1, r.text


def test_errors_do_not_show_the_servers_folders(server: Server, client: httpx.Client) -> None:
    r = client.post(f"/v1/models/{MODEL}/activate", json={"version": 99}, headers=server.admin())
    assert r.status_code == 404 and "no version 99" in r.json()["detail"], r.text
    repo = str(server.settings.repo)
    for text in (r.text, client.get("/v1/models").text):
        assert repo not in text and str(server.settings.repo.parent) not in text


def test_an_empty_goal_id_is_a_400_even_beside_a_goal_image(client: httpx.Client) -> None:
    image = encode_png(images(1)[0])
    r = client.post("/v1/reward", json={"images": pngs(images(1)), "goal_id": "", "goal_image": image})
    assert r.status_code == 400 and "goal_id '' is invalid" in r.json()["detail"], r.text
