"""The wire formats of the reward service, importable by any client without service code.

Three encodings, specified byte for byte in docs/wire.md:

- npy (`application/x-npy`): a NumPy .npy file holding one C-order array. Parsed here by hand with
  a whitelist of dtypes, so no object array (and so no pickle) can ever be loaded.
- base64 PNG: one RGB image per string, for JSON bodies.
- DPN tensor frames (`application/x-dpn-tensor`, used over Zenoh): a 8-byte header, the dims, and
  the raw little-endian bytes; a message is one or more frames back to back.

Every decoder raises `WireError` (a ValueError) whose message names what is wrong.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import math
import re
import struct
from typing import Any, NoReturn, cast

import numpy as np
from PIL import Image, UnidentifiedImageError

NPY_MEDIA_TYPE = "application/x-npy"
FRAME_MEDIA_TYPE = "application/x-dpn-tensor"
JSON_MEDIA_TYPE = "application/json"

NPY_MAGIC = b"\x93NUMPY"
# Little-endian or byte-order-free dtypes only: a server never has to guess or swap.
NPY_DTYPES: dict[str, np.dtype[Any]] = {
    "|u1": np.dtype(np.uint8),
    "<f4": np.dtype(np.float32),
    "<i8": np.dtype(np.int64),
}
MAX_NPY_HEADER = 4096
MAX_NDIM = 4

FRAME_MAGIC = b"DPNT"
FRAME_VERSION = 1
FRAME_DTYPES: dict[int, np.dtype[Any]] = {1: np.dtype("|u1"), 2: np.dtype("<f4")}
FRAME_CODES = {dtype.str: code for code, dtype in FRAME_DTYPES.items()}
FRAME_HEADER = struct.Struct("<4sBBBB")  # magic, version, dtype code, ndim, reserved (0)

# PNGs are checked against this before their pixels are decoded (decompression bombs).
MAX_PNG_SIDE = 1024


class WireError(ValueError):
    """Bytes that do not follow docs/wire.md; the message names the problem."""


# ---------------------------------------------------------------- npy


def encode_npy(array: np.ndarray) -> bytes:
    """`array` as npy version 1.0 bytes (C order, little-endian)."""
    array = np.asarray(array)  # not ascontiguousarray: that makes a 0-d array 1-d; tobytes orders it
    descr = str(np.lib.format.dtype_to_descr(array.dtype.newbyteorder("<")))
    if descr not in NPY_DTYPES:
        raise WireError(f"dtype {array.dtype} cannot be sent; use one of {sorted(NPY_DTYPES)}")
    shape = repr(tuple(int(d) for d in array.shape))
    header = f"{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}"
    # The npy spec pads the header with spaces and a newline so the data starts 64-byte aligned.
    total = len(NPY_MAGIC) + 4 + len(header) + 1
    header += " " * (-total % 64) + "\n"
    data = array.astype(NPY_DTYPES[descr], copy=False).tobytes(order="C")
    return NPY_MAGIC + bytes((1, 0)) + struct.pack("<H", len(header)) + header.encode("latin1") + data


# The header is parsed by hand, not with ast.literal_eval: on CPython 3.11 the AST constructor keeps its
# recursion depth in interpreter-wide state, so AST work in another thread (or in a __del__ the GC runs
# mid-parse) makes literal_eval raise "SystemError: AST constructor recursion depth mismatch"
# (python/cpython#106905), a random HTTP 500 under load. This grammar is only what numpy writes:
# a dict of quoted-string keys whose values are strings, True/False, decimal ints or flat tuples.

# No escapes in strings (no dtype needs one). A word is classified by `_HeaderParser.scalar`, so 0x10,
# 1_000, 1e3, None or b'' reach it whole and are refused by name; any other non-space character is bad.
_TOKEN = re.compile(r"""'[^'\\\n]*'|"[^"\\\n]*"|[-+.0-9A-Za-z_]+|[{}()\[\]:,]|(?P<bad>[^ \t\n\r\f\v])""")
_INT = re.compile(r"-?(?:0|[1-9][0-9]*)")
_MAX_DIGITS = 19  # past any real dim, and keeps every message that shows a shape short

_Scalar = str | int  # bool is an int
_Value = _Scalar | tuple[_Scalar, ...] | list[_Scalar]


def _clip(value: object, limit: int = 60) -> str:
    """repr(value), cut to `limit` characters: a message never echoes much of a client's bytes."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _show(token: str) -> str:
    return _clip(token, 30) if token else "the end"


class _HeaderParser:
    """Recursive descent over the tokens of one npy header dict."""

    def __init__(self, text: str) -> None:
        self.tokens: list[tuple[int, str]] = []
        for match in _TOKEN.finditer(text):
            if match.lastgroup == "bad":
                char = match.group()
                what = "unterminated or escaped string" if char in "'\"" else f"unexpected {char!r}"
                self.fail(what, match.start())
            self.tokens.append((match.start(), match.group()))
        self.tokens.append((len(text), ""))  # the end, so a lookahead never runs off the list
        self.index = 0

    @staticmethod
    def fail(what: str, pos: int) -> NoReturn:
        raise WireError(f"npy header is not a Python literal dict ({what} at character {pos})")

    def peek(self) -> str:
        return self.tokens[self.index][1]

    def take(self, expected: str | None = None) -> str:
        pos, token = self.tokens[self.index]
        if expected is not None and token != expected:
            self.fail(f"expected {expected!r}, found {_show(token)}", pos)
        self.index += 1
        return token

    def header(self) -> dict[str, _Value]:
        self.take("{")
        fields: dict[str, _Value] = {}
        while self.peek() != "}":
            pos, key = self.tokens[self.index]
            if key[:1] not in ("'", '"'):
                self.fail(f"a key must be a quoted string, found {_show(key)}", pos)
            self.index += 1
            if key[1:-1] in fields:
                raise WireError(f"npy header repeats the key {_clip(key[1:-1], 30)}")
            self.take(":")
            fields[key[1:-1]] = self.value()
            if self.peek() != "}":
                self.take(",")
        self.take("}")
        pos, rest = self.tokens[self.index]
        if rest:
            self.fail(f"{_show(rest)} after the closing brace", pos)
        return fields

    def value(self) -> _Value:
        if self.peek() not in ("(", "["):
            return self.scalar()
        close = ")" if self.take() == "(" else "]"
        items: list[_Scalar] = []
        comma = False
        while self.peek() != close:
            if self.peek() in ("(", "[", "{"):
                self.fail("nested containers are not accepted", self.tokens[self.index][0])
            items.append(self.scalar())
            if self.peek() != close:
                self.take(",")
                comma = True
        self.take(close)
        if close == "]":
            return items
        # As in Python, "(5)" is the int 5: only a comma makes a one-item tuple.
        return items[0] if len(items) == 1 and not comma else tuple(items)

    def scalar(self) -> _Scalar:
        pos, token = self.tokens[self.index]
        self.index += 1
        if token[:1] in ("'", '"'):
            return token[1:-1]
        if token in ("True", "False"):
            return token == "True"
        if _INT.fullmatch(token):
            if len(token.lstrip("-")) > _MAX_DIGITS:
                self.fail(f"an integer of more than {_MAX_DIGITS} digits", pos)
            return int(token)
        self.fail(f"expected a quoted string, True, False or a decimal integer, found {_show(token)}", pos)


def decode_npy(data: bytes) -> np.ndarray:
    """Parse npy bytes into a (read-only) array; refuses object dtypes, Fortran order and bad lengths."""
    if len(data) < 10 or not data.startswith(NPY_MAGIC):
        raise WireError("body is not an npy array: it must start with the bytes \\x93NUMPY")
    major = data[6]
    if major == 1:
        (header_len,), start = struct.unpack_from("<H", data, 8), 10
    elif major in (2, 3):
        if len(data) < 12:
            raise WireError("npy header is truncated")
        (header_len,), start = struct.unpack_from("<I", data, 8), 12
    else:
        raise WireError(f"npy format version {major}.{data[7]} is not supported (use 1.0, 2.0 or 3.0)")
    if header_len > MAX_NPY_HEADER:
        raise WireError(f"npy header is {header_len} bytes; at most {MAX_NPY_HEADER} are accepted")
    if len(data) < start + header_len:
        raise WireError("npy header is truncated")
    try:
        text = data[start : start + header_len].decode("utf-8" if major == 3 else "latin1")
    except UnicodeDecodeError as exc:
        raise WireError(f"npy header is not UTF-8 ({exc.reason} at byte {exc.start})") from exc
    header = _HeaderParser(text).header()
    if set(header) != {"descr", "fortran_order", "shape"}:
        raise WireError("npy header must be a dict with exactly the keys descr, fortran_order and shape")
    descr, fortran, shape = header["descr"], header["fortran_order"], header["shape"]
    if not isinstance(descr, str) or descr not in NPY_DTYPES:
        raise WireError(
            f"npy dtype {_clip(descr)} is not accepted; use one of {sorted(NPY_DTYPES)} (images: '|u1')"
        )
    if fortran is not False:
        raise WireError("npy fortran_order must be False (C order)")
    if (
        not isinstance(shape, tuple)
        or len(shape) > MAX_NDIM
        or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
    ):
        raise WireError(
            f"npy shape must be a tuple of at most {MAX_NDIM} non-negative ints, got {_clip(shape)}"
        )
    dims = cast(tuple[int, ...], shape)
    dtype = NPY_DTYPES[descr]
    expected = math.prod(dims) * dtype.itemsize
    body = memoryview(data)[start + header_len :]
    if len(body) != expected:
        raise WireError(f"npy data is {len(body)} bytes but shape {list(dims)} of {descr} needs {expected}")
    try:
        return np.frombuffer(body, dtype=dtype).reshape(dims)
    except ValueError as exc:  # a zero-size shape whose other dims are past what numpy can index
        raise WireError(f"npy shape {list(dims)} is impossibly large") from exc


# ---------------------------------------------------------------- images


def check_image_batch(array: np.ndarray, what: str = "images") -> np.ndarray:
    """Return `array` if it is uint8 [N, H, W, 3] with N >= 1; raise WireError naming the problem."""
    if array.dtype != np.uint8:
        raise WireError(f"{what} must be uint8, got {array.dtype}")
    if array.ndim != 4 or array.shape[-1] != 3:
        raise WireError(f"{what} must have shape [N, H, W, 3], got {list(array.shape)}")
    if array.shape[0] == 0:
        raise WireError(f"{what} must hold at least one image")
    return array


def encode_png(image: np.ndarray) -> str:
    """One uint8 [H, W, 3] image as a base64 (standard alphabet, padded) PNG string."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        raise WireError(f"a PNG image must be uint8 [H, W, 3], got {image.dtype} {list(image.shape)}")
    buffer = io.BytesIO()
    Image.fromarray(image, mode="RGB").save(buffer, format="PNG", compress_level=1)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


# Pillow's messages can hold reprs like <_io.BytesIO object at 0x7f...>: an address is no business of a
# client, and the reason stays short.
_REPR = re.compile(r"\s*(?:<[^<>]*>|\b0x[0-9a-fA-F]{6,}\b)")


def _reason(exc: Exception) -> str:
    text = _REPR.sub("", str(exc)).strip() or type(exc).__name__
    return text if len(text) <= 100 else text[:97] + "..."


def decode_png(text: str, what: str = "image") -> np.ndarray:
    """A base64 PNG string into uint8 [H, W, 3]; only 8-bit RGB PNGs are accepted."""
    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise WireError(f"{what} is not valid base64 ({_reason(exc)})") from exc
    try:
        with Image.open(io.BytesIO(raw), formats=["PNG"]) as img:
            if max(img.size) > MAX_PNG_SIDE:
                raise WireError(
                    f"{what} is {img.size[0]}x{img.size[1]}; at most {MAX_PNG_SIDE} pixels a side"
                )
            # Pillow opens 16-bit RGB as mode "RGB" too (keeping the high bytes), so the IHDR's bit
            # depth and colour type (bytes 24-25 of a PNG) decide: 8 and 2 (truecolour).
            if img.mode != "RGB" or raw[24:26] != b"\x08\x02":
                depth = raw[24] if len(raw) > 24 else "?"
                raise WireError(
                    f"{what} must be an 8-bit RGB PNG, got mode {img.mode!r} at bit depth {depth}"
                )
            img.load()
            array = np.asarray(img, dtype=np.uint8)
    except WireError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise WireError(f"{what} is not a decodable PNG ({_reason(exc)})") from exc
    return array


def decode_png_batch(texts: list[str], what: str = "images") -> np.ndarray:
    """Base64 PNG strings of one size into uint8 [N, H, W, 3]."""
    if not texts:
        raise WireError(f"{what} must hold at least one image")
    arrays = [decode_png(t, f"{what}[{i}]") for i, t in enumerate(texts)]
    first = arrays[0].shape
    for i, a in enumerate(arrays):
        if a.shape != first:
            raise WireError(
                f"{what}[{i}] is {a.shape[1]}x{a.shape[0]} but {what}[0] is {first[1]}x{first[0]}"
            )
    return np.stack(arrays)


# ---------------------------------------------------------------- DPN tensor frames


def encode_frames(*arrays: np.ndarray) -> bytes:
    """Arrays as DPN tensor frames back to back."""
    parts = []
    for array in arrays:
        array = np.ascontiguousarray(array)
        code = FRAME_CODES.get(array.dtype.newbyteorder("<").str)
        if code is None:
            raise WireError(f"dtype {array.dtype} cannot be framed; use uint8 or float32")
        if not 1 <= array.ndim <= MAX_NDIM:
            raise WireError(f"a frame holds 1 to {MAX_NDIM} dims, got {array.ndim}")
        dims = struct.pack(f"<{array.ndim}I", *array.shape)
        parts += [FRAME_HEADER.pack(FRAME_MAGIC, FRAME_VERSION, code, array.ndim, 0), dims]
        parts.append(array.astype(array.dtype.newbyteorder("<"), copy=False).tobytes(order="C"))
    return b"".join(parts)


def decode_frames(data: bytes, max_frames: int = 4) -> list[np.ndarray]:
    """Split a message of DPN tensor frames into (read-only) arrays."""
    arrays: list[np.ndarray] = []
    offset = 0
    view = memoryview(data)
    while offset < len(data):
        index = len(arrays)
        if index == max_frames:
            raise WireError(f"message holds more than {max_frames} frames")
        if len(data) - offset < FRAME_HEADER.size:
            raise WireError(f"frame {index}: truncated header ({len(data) - offset} bytes)")
        magic, version, code, ndim, reserved = FRAME_HEADER.unpack_from(data, offset)
        if magic != FRAME_MAGIC:
            raise WireError(f"frame {index}: bad magic {magic!r}, expected {FRAME_MAGIC!r}")
        if version != FRAME_VERSION:
            raise WireError(f"frame {index}: version {version} is not supported (expected {FRAME_VERSION})")
        if code not in FRAME_DTYPES:
            raise WireError(f"frame {index}: unknown dtype code {code} (1 = uint8, 2 = float32)")
        if not 1 <= ndim <= MAX_NDIM or reserved != 0:
            raise WireError(f"frame {index}: ndim must be 1..{MAX_NDIM} and the reserved byte 0")
        offset += FRAME_HEADER.size
        if len(data) - offset < 4 * ndim:
            raise WireError(f"frame {index}: truncated dims")
        shape = struct.unpack_from(f"<{ndim}I", data, offset)
        offset += 4 * ndim
        dtype = FRAME_DTYPES[code]
        size = math.prod(shape) * dtype.itemsize
        if len(data) - offset < size:
            raise WireError(
                f"frame {index}: shape {list(shape)} needs {size} data bytes, {len(data) - offset} left"
            )
        arrays.append(np.frombuffer(view[offset : offset + size], dtype=dtype).reshape(shape))
        offset += size
    if not arrays:
        raise WireError("message is empty: expected at least one frame")
    return arrays


def decode_attachment(data: bytes | None) -> dict[str, Any]:
    """A Zenoh attachment: UTF-8 JSON object (or nothing, meaning {})."""
    if not data:
        return {}
    try:
        value = json.loads(data.decode("utf-8"))
    # ValueError covers JSONDecodeError and integers over Python's 4300-digit limit.
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise WireError(f"attachment is not UTF-8 JSON ({exc})") from exc
    if not isinstance(value, dict):
        raise WireError("attachment must be a JSON object")
    return value


def encode_attachment(fields: dict[str, Any]) -> bytes:
    return json.dumps(fields, separators=(",", ":")).encode("utf-8")
