"""The wire formats of docs/wire.md: round trips, the exact bytes, and strict refusals."""

from __future__ import annotations

import base64
import io
import pickle
import struct

import numpy as np
import pytest

from metric.wire import (
    WireError,
    check_image_batch,
    decode_attachment,
    decode_frames,
    decode_npy,
    decode_png,
    decode_png_batch,
    encode_frames,
    encode_npy,
    encode_png,
)

RNG = np.random.default_rng(0)
BATCH = RNG.integers(0, 256, (3, 8, 8, 3), dtype=np.uint8)


def saved(array: np.ndarray, **kwargs: object) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, **kwargs)  # type: ignore[arg-type]
    return buffer.getvalue()


@pytest.mark.parametrize(
    "array", [BATCH, RNG.random((4, 5)).astype(np.float32), np.arange(3), np.zeros((0, 2, 2, 3), np.uint8)]
)
def test_npy_round_trips_and_numpy_reads_it(array: np.ndarray) -> None:
    data = encode_npy(array)
    np.testing.assert_array_equal(decode_npy(data), array)
    np.testing.assert_array_equal(np.load(io.BytesIO(data)), array)
    assert (data.index(b"\n") + 1) % 64 == 0  # the data starts 64-byte aligned


def test_npy_reads_numpy_files_of_each_version() -> None:
    np.testing.assert_array_equal(decode_npy(saved(BATCH)), BATCH)
    header = b"{'descr': '|u1', 'fortran_order': False, 'shape': (3, 8, 8, 3), }"
    v2 = b"\x93NUMPY\x02\x00" + struct.pack("<I", len(header)) + header + BATCH.tobytes()
    np.testing.assert_array_equal(decode_npy(v2), BATCH)


def test_npy_header_bytes_are_as_documented() -> None:
    data = encode_npy(np.zeros((2, 4, 4, 3), np.uint8))
    assert data[:8] == b"\x93NUMPY\x01\x00"
    (length,) = struct.unpack("<H", data[8:10])
    assert (
        data[10 : 10 + length].rstrip()
        == b"{'descr': '|u1', 'fortran_order': False, 'shape': (2, 4, 4, 3), }"
    )
    assert len(data) == 10 + length + 2 * 4 * 4 * 3


BAD_NPY = {
    "empty": (b"", "must start with"),
    "pickle": (pickle.dumps(BATCH), "must start with"),
    "object dtype": (saved(np.array([None, 1], dtype=object), allow_pickle=True), "'|O' is not accepted"),
    "float64": (saved(np.zeros(2)), "'<f8' is not accepted"),
    "fortran": (saved(np.asfortranarray(BATCH)), "fortran_order must be False"),
    "short data": (saved(BATCH)[:-1], "needs 576"),
    "long data": (saved(BATCH) + b"x", "needs 576"),
    "bad version": (b"\x93NUMPY\x09\x00" + b"\0" * 10, "version 9.0"),
    "huge header": (b"\x93NUMPY\x02\x00" + struct.pack("<I", 1 << 30), "at most 4096"),
    "code in header": (b"\x93NUMPY\x01\x00\x10\x00__import__('os')", "not a Python literal"),
    "extra key": (
        b"\x93NUMPY\x01\x00"
        + struct.pack("<H", 64)
        + b"{'descr': '|u1', 'fortran_order': False, 'shape': (1,), 'x': 1}".ljust(64),
        "exactly the keys",
    ),
    "negative dim": (
        b"\x93NUMPY\x01\x00"
        + struct.pack("<H", 64)
        + b"{'descr': '|u1', 'fortran_order': False, 'shape': (-1,)}".ljust(64),
        "non-negative",
    ),
    "5 dims": (saved(np.zeros((1, 1, 1, 1, 1), np.uint8)), "at most 4"),
}


@pytest.mark.parametrize("case", list(BAD_NPY))
def test_npy_refusals_name_the_problem(case: str) -> None:
    data, message = BAD_NPY[case]
    with pytest.raises(WireError, match=None) as info:
        decode_npy(data)
    assert message in str(info.value)


def test_image_batch_checks() -> None:
    check_image_batch(BATCH)
    for bad, message in [
        (BATCH.astype(np.float32), "uint8"),
        (BATCH[..., :2], "[N, H, W, 3]"),
        (BATCH[0], "[N, H, W, 3]"),
        (BATCH[:0], "at least one"),
    ]:
        with pytest.raises(WireError, match=None) as info:
            check_image_batch(bad)
        assert message in str(info.value)


def test_png_round_trip_and_refusals() -> None:
    text = encode_png(BATCH[0])
    np.testing.assert_array_equal(decode_png(text), BATCH[0])
    np.testing.assert_array_equal(decode_png_batch([encode_png(x) for x in BATCH]), BATCH)
    with pytest.raises(WireError, match="not valid base64"):
        decode_png("***")
    with pytest.raises(WireError, match="not a decodable PNG"):
        decode_png(base64.b64encode(b"\x89PNG\r\n\x1a\n truncated").decode())
    with pytest.raises(WireError, match="at least one"):
        decode_png_batch([])


def test_png_size_is_checked_before_decoding() -> None:
    from PIL import Image

    buffer = io.BytesIO()
    Image.new("RGB", (4000, 10)).save(buffer, format="PNG")
    with pytest.raises(WireError, match="at most 1024"):
        decode_png(base64.b64encode(buffer.getvalue()).decode())


def test_frames_round_trip_and_exact_bytes() -> None:
    rewards = np.array([-1.0, -2.5], np.float32)
    data = encode_frames(BATCH, rewards)
    images, back = decode_frames(data)
    np.testing.assert_array_equal(images, BATCH)
    np.testing.assert_array_equal(back, rewards)
    assert data[:8] == b"DPNT\x01\x01\x04\x00"
    assert struct.unpack("<4I", data[8:24]) == (3, 8, 8, 3)
    tail = data[24 + BATCH.nbytes :]
    assert tail == b"DPNT\x01\x02\x01\x00" + struct.pack("<I", 2) + struct.pack("<2f", -1.0, -2.5)


BAD_FRAMES = {
    "empty": (b"", "empty"),
    "magic": (b"XXXX\x01\x01\x01\x00" + struct.pack("<I", 1) + b"\0", "bad magic"),
    "version": (b"DPNT\x02\x01\x01\x00" + struct.pack("<I", 1) + b"\0", "version 2"),
    "dtype": (b"DPNT\x01\x07\x01\x00" + struct.pack("<I", 1) + b"\0", "dtype code 7"),
    "ndim": (b"DPNT\x01\x01\x09\x00", "ndim"),
    "reserved": (b"DPNT\x01\x01\x01\x05" + struct.pack("<I", 1) + b"\0", "reserved"),
    "short header": (b"DPNT\x01", "truncated header"),
    "short dims": (b"DPNT\x01\x01\x02\x00\x01\x00", "truncated dims"),
    "short data": (encode_frames(BATCH)[:-1], "needs 576"),
    "too many": (encode_frames(*[np.zeros(1, np.uint8)] * 5), "more than 4"),
}


@pytest.mark.parametrize("case", list(BAD_FRAMES))
def test_frame_refusals_name_the_problem(case: str) -> None:
    data, message = BAD_FRAMES[case]
    with pytest.raises(WireError) as info:
        decode_frames(data)
    assert message in str(info.value)


def test_attachments() -> None:
    assert decode_attachment(None) == {}
    assert decode_attachment(b'{"goal_id": "g"}') == {"goal_id": "g"}
    with pytest.raises(WireError, match="JSON object"):
        decode_attachment(b"[1]")
    with pytest.raises(WireError, match="UTF-8 JSON"):
        decode_attachment(b"\xff")
