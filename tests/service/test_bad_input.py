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
from service_helpers import MODEL, SIZE, Server, images, pngs

from metric.wire import NPY_MEDIA_TYPE, encode_npy, encode_png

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
