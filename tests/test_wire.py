"""The wire formats of docs/wire.md: round trips, the exact bytes, and strict refusals."""

from __future__ import annotations

import ast
import base64
import contextlib
import functools
import gc
import io
import math
import pickle
import struct
import sys
import threading
from collections.abc import Callable

import numpy as np
import pytest

from metric.wire import (
    NPY_MAGIC,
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


def npy(header: str, body: bytes = b"", version: int = 1) -> bytes:
    """An npy file with `header` verbatim (version 1.0 or 2.0)."""
    raw = header.encode("latin1")
    length = struct.pack("<H", len(raw)) if version == 1 else struct.pack("<I", len(raw))
    return NPY_MAGIC + bytes((version, 0)) + length + raw + body


@pytest.mark.parametrize("dtype", ["|u1", "<f4", "<i8"])
@pytest.mark.parametrize("shape", [(), (5,), (0,), (2, 3), (1, 2, 3), (2, 1, 3, 2), (0, 4, 4, 3)])
def test_npy_reads_every_header_numpy_writes(dtype: str, shape: tuple[int, ...]) -> None:
    array = (np.arange(math.prod(shape)) % 200).astype(dtype).reshape(shape)
    files = [saved(array), encode_npy(array)]
    for write in (np.lib.format.write_array_header_1_0, np.lib.format.write_array_header_2_0):
        buffer = io.BytesIO()
        write(buffer, np.lib.format.header_data_from_array_1_0(array))
        files.append(buffer.getvalue() + array.tobytes())
    for data in files:
        back = decode_npy(data)
        assert back.dtype == array.dtype and back.shape == shape
        np.testing.assert_array_equal(back, array)


# Headers numpy does not write but a Python literal reader takes; all describe two float32s.
GOOD_HEADERS = {
    "keys reordered": "{'shape': (2,), 'fortran_order': False, 'descr': '<f4'}",
    "double quotes": '{"descr": "<f4", "fortran_order": False, "shape": (2,)}',
    "no spaces": "{'descr':'<f4','fortran_order':False,'shape':(2,)}",
    "trailing commas": "{'descr': '<f4', 'fortran_order': False, 'shape': (2,),}",
    "whitespace": "\t{ 'descr' :\n'<f4' ,\r\n 'fortran_order' : False , 'shape' : ( 2 , ) , }   \n",
    "parenthesized string": "{'descr': ('<f4'), 'fortran_order': False, 'shape': (2,)}",
}


@pytest.mark.parametrize("case", list(GOOD_HEADERS))
def test_npy_header_variants_are_read(case: str) -> None:
    floats = np.array([1.5, -2.0], np.float32)
    np.testing.assert_array_equal(decode_npy(npy(GOOD_HEADERS[case], floats.tobytes())), floats)
    np.testing.assert_array_equal(decode_npy(npy(GOOD_HEADERS[case], floats.tobytes(), 2)), floats)


def header(shape: str = "(2,)", descr: str = "'<f4'", fortran: str = "False") -> str:
    return f"{{'descr': {descr}, 'fortran_order': {fortran}, 'shape': {shape}}}"


BAD_HEADERS = {
    "duplicate key": (header()[:-1] + ", 'shape': (2,)}", "repeats the key 'shape'"),
    "missing key": ("{'descr': '<f4', 'shape': (2,)}", "exactly the keys"),
    "unquoted key": ("{descr: '<f4'}", "key must be a quoted string, found 'descr'"),
    "list shape": (header("[2]"), "must be a tuple"),
    "parenthesized int": (header("(2)"), "must be a tuple"),
    "bool dim": (header("(True, 1)"), "non-negative ints"),
    "negative dim": (header("(2, -1)"), "non-negative ints"),
    "hex dim": (header("(0x10,)"), "found '0x10'"),
    "underscore dim": (header("(1_000,)"), "found '1_000'"),
    "float dim": (header("(2.0,)"), "found '2.0'"),
    "leading zero": (header("(02,)"), "found '02'"),
    "huge dim": (header("(" + "9" * 30 + ",)"), "more than 19 digits"),
    "zero-size overflow": (header("(0, 9999999999999999999)"), "impossibly large"),
    "zero-size too big": (header("(0, 4611686018427387904)"), "impossibly large"),
    "nested": (header("((2,),)"), "nested containers"),
    "dict value": (header("{}"), "found '{'"),
    "missing comma": (header("(1 2)"), "expected ',', found '2'"),
    "empty item": (header("(,)"), "found ','"),
    "None order": (header(fortran="None"), "found 'None'"),
    "zero order": (header(fortran="0"), "fortran_order must be False"),
    "string order": (header(fortran="'False'"), "fortran_order must be False"),
    "bool descr": (header(descr="True"), "dtype True is not accepted"),
    "bytes descr": (header(descr="b'<f4'"), "found 'b'"),
    "escaped descr": (header(descr="'\\x3cf4'"), "escaped string"),
    "unterminated": ("{'descr': '<f4, 'fortran_order': False}", "unterminated or escaped string"),
    "unterminated at end": ("{'descr': '<f4   \n", "unterminated"),
    "unclosed dict": (header()[:-1], "found the end"),
    "junk after": (header() + " x", "'x' after the closing brace"),
    "comment": (header() + "  # hi", "unexpected '#'"),
    "no-break space": (header().replace(" ", "\xa0", 1), "unexpected '\\xa0'"),
    "empty": ("", "expected '{', found the end"),
    "call": ("dict(descr, shape)", "expected '{', found 'dict'"),
}


@pytest.mark.parametrize("case", list(BAD_HEADERS))
def test_npy_header_refusals(case: str) -> None:
    text, message = BAD_HEADERS[case]
    with pytest.raises(WireError) as info:
        decode_npy(npy(text))
    assert message in str(info.value)


def test_npy_messages_are_bounded() -> None:
    long = "x" * 3000
    texts = [header(descr=repr(long)), "{" + repr(long) + ": 1}", header(fortran=long), header() + long]
    for text in [*texts, header("(" + "1, " * 900 + ")"), "{'descr': '" + long]:
        with pytest.raises(WireError) as info:
            decode_npy(npy(text))
        assert len(str(info.value)) < 200


class Cycle:
    """Garbage only the GC frees: its __del__ runs Python code, where the GIL can pass to another
    thread, inside whatever allocation set off the collection (an AST constructor's, say)."""

    def __init__(self) -> None:
        self.me = self

    def __del__(self) -> None:
        sum(range(20))


def hammer(decode: Callable[[bytes], np.ndarray], threads: int = 16, calls: int = 100) -> list[str]:
    """What went wrong running `decode` in many threads under GC pressure and constant thread switches
    (a function of `decode`, so it can be pointed at an old implementation by hand)."""
    arrays: list[np.ndarray] = [BATCH, np.zeros(5, np.float32), np.arange(6).reshape(2, 3), np.array(7)]
    cases = [(data, a) for a in arrays for data in (encode_npy(a), saved(a))]
    errors: list[str] = []
    done = threading.Event()

    def work() -> None:
        for i in range(calls):
            Cycle()
            data, want = cases[i % len(cases)]
            try:
                got = decode(data)
            except Exception as exc:
                errors.append(repr(exc)[:100])
                continue
            if got.dtype != want.dtype or got.shape != want.shape or not np.array_equal(got, want):
                errors.append(f"wrong array for case {i % len(cases)}")

    def parse() -> None:  # AST work beside the decoders, as other requests or libraries may do
        while not done.is_set():
            Cycle()
            with contextlib.suppress(SystemError):
                ast.parse("(" * 40 + "1" + ")" * 40)

    switch, threshold = sys.getswitchinterval(), gc.get_threshold()
    sys.setswitchinterval(1e-6)
    gc.set_threshold(10)
    try:
        pool = [threading.Thread(target=run) for run in [parse] + [work] * threads]
        for thread in pool:
            thread.start()
        for thread in pool[1:]:
            thread.join()
        done.set()
        pool[0].join()
    finally:
        sys.setswitchinterval(switch)
        gc.set_threshold(*threshold)
    return errors


def test_npy_decoding_survives_threads_and_gc() -> None:
    # The ast.literal_eval parser this replaced failed here on CPython 3.11.7 in every run, in 2 to 100
    # of its 1600 calls: "AST constructor recursion depth mismatch" (python/cpython#106905).
    assert hammer(decode_npy) == []


AUDIT = threading.local()


def audit(event: str, args: tuple[object, ...]) -> None:
    events = getattr(AUDIT, "events", None)
    if events is not None and event in ("compile", "exec"):
        events.append(event)


@functools.cache
def install_audit_hook() -> None:
    sys.addaudithook(audit)  # for the rest of the process: hooks cannot be removed, hence AUDIT


def test_npy_decoding_compiles_nothing() -> None:
    # Deterministic where the hammer is statistical: literal_eval compiles, and compiling is what
    # shares the AST constructor's state between threads.
    install_audit_hook()
    events: list[str] = []
    AUDIT.events = events
    try:
        decode_npy(encode_npy(BATCH))
        decode_npy(saved(np.zeros((2, 3), np.int64)))
        for text in [*(text for text, _ in BAD_HEADERS.values()), *GOOD_HEADERS.values()]:
            with contextlib.suppress(WireError):
                decode_npy(npy(text))
    finally:
        AUDIT.events = None
    assert events == []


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


GOOD_PNG = base64.b64decode(encode_png(BATCH[0]))
BAD_PNGS = {
    "garbage": b"this is not an image at all",
    "empty": b"",
    "signature only": GOOD_PNG[:8],
    "truncated": GOOD_PNG[: len(GOOD_PNG) // 2],
    "truncated IHDR": GOOD_PNG[:20],
    "zeroed pixels": GOOD_PNG[:41] + bytes(20) + GOOD_PNG[61:],  # the IDAT payload starts at byte 41
    "jpeg": b"\xff\xd8\xff\xe0\x00\x10JFIF\x00\x01\x01" + bytes(64),
    "gif": b"GIF89a" + bytes(32),
}


@pytest.mark.parametrize("case", [*BAD_PNGS, "base64 digits", "base64 padding", "base64 length"])
def test_png_refusals_hold_no_object_reprs(case: str) -> None:
    # Pillow says "cannot identify image file <_io.BytesIO object at 0x7f...>"; no address may leave.
    bad_base64 = {"base64 digits": "***", "base64 padding": "abc", "base64 length": "a" * 5001}
    text = bad_base64[case] if case in bad_base64 else base64.b64encode(BAD_PNGS[case]).decode()
    for decode, prefix in [(decode_png, "image "), (lambda t: decode_png_batch([t]), "images[0] ")]:
        with pytest.raises(WireError, match=r"PNG|base64") as info:
            decode(text)
        message = str(info.value)
        assert message.startswith(prefix) and len(message) < 160
        assert "0x" not in message and "object at" not in message and "<" not in message
    if case in ("garbage", "jpeg"):
        assert message == "images[0] is not a decodable PNG (cannot identify image file)"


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
