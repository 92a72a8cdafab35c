"""An encoder version as an ONNX model, and a cache of those keyed by the weights' sha256.

The exporter is pinned: `torch.onnx.export(dynamo=True)` at opset `OPSET`, with a dynamic batch
dimension. A cached file is named by the weights' sha256, the opset, the exporter and the torch
version, and its sidecar JSON records the same and the file's own sha256; a file whose sidecar
disagrees is exported again. A cached file is still only a candidate: the service compares its
outputs with torch's at every load (service/runtime.py) before it serves anything with it.

onnx and onnxscript (the `onnx` extra) are imported only when a version is exported.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import os
import uuid
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

OPSET = 18
EXPORTER = "torch.onnx.export(dynamo=True)"
INPUT, OUTPUT = "images", "embeddings"
MAX_BATCH = 1 << 16  # the batch dimension's upper bound in the exported graph

log = logging.getLogger("dpn.onnx")


class ExportError(Exception):
    """The encoder could not be exported (or the export is unusable); the message says why."""


@dataclass(frozen=True)
class ExportKey:
    """What an exported file depends on besides the code: the cache key, and its sidecar's content."""

    weights_sha256: str
    """sha256 of the version's weights file (its manifest's weights_sha256)."""
    image_size: int
    """Side of the square uint8 frames the graph takes."""
    opset: int = OPSET
    """ONNX opset of the export."""
    exporter: str = EXPORTER
    """How it was exported."""
    torch_version: str = torch.__version__
    """The torch that exported it (another torch may trace the same module differently)."""

    def stem(self) -> str:
        tag = hashlib.sha256(f"{self.opset}|{self.exporter}|{self.torch_version}".encode()).hexdigest()[:12]
        return f"{self.weights_sha256}-{self.image_size}px-opset{self.opset}-{tag}"


@contextmanager
def _quiet_exporter() -> Iterator[None]:
    """The exporter logs optional op registries it skips (torchvision) and warns about tracing
    details; none of it concerns a served encoder, whose export is checked by its outputs instead."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def export_onnx(encoder: nn.Module, image_size: int, opset: int = OPSET) -> bytes:
    """The serialized ONNX model of `encoder` (uint8 [N, S, S, 3] -> float32 [N, D], N dynamic)."""
    try:
        import onnx  # noqa: F401  (the exporter needs it and onnxscript; say so plainly if absent)
        import onnxscript  # noqa: F401
    except ImportError as exc:
        raise ExportError(f"the ONNX exporter needs the onnx extra ({exc.name} is not installed)") from exc
    # A copy: tracing swaps a module's parameters for fake ones while it runs, and the caller's
    # module may be in use on another thread.
    module = copy.deepcopy(encoder).eval()
    example = torch.zeros((2, image_size, image_size, 3), dtype=torch.uint8)
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    try:
        with _quiet_exporter():
            program = torch.onnx.export(
                module,
                (example,),
                None,
                dynamo=True,
                opset_version=opset,
                input_names=[INPUT],
                output_names=[OUTPUT],
                dynamic_shapes={"images": {0: batch}},
                verbose=False,
            )
        if program is None:
            raise ExportError("the exporter returned no program")
        proto = program.model_proto
    except ExportError:
        raise
    except Exception as exc:  # the exporter's failures come as many types; each means "not this one"
        raise ExportError(f"{type(exc).__name__}: {str(exc).strip().splitlines()[0][:300]}") from exc
    dims = proto.graph.input[0].type.tensor_type.shape.dim
    if not dims or not dims[0].dim_param:
        # A Python int taken from a tensor's shape (len(x)) fixes the batch size in the graph.
        raise ExportError("the export fixed the batch dimension (a shape read as a Python number?)")
    data: bytes = proto.SerializeToString()
    return data


@dataclass(frozen=True)
class Exported:
    """An ONNX model and where it came from."""

    model: bytes
    source: str
    """'cache' (read from the cache and matching its sidecar), 'exported', or 'exported (<why not cached>)'."""


def cached_export(encoder: nn.Module, key: ExportKey, cache: Path | None, refresh: bool = False) -> Exported:
    """The ONNX model for `key`: the cached file if its sidecar matches (and not `refresh`), else a
    fresh export written to the cache (atomically: replicas may share one). A cache that cannot be
    read or written costs a fresh export, never the version. Raises ExportError if the export fails."""
    if cache is not None and not refresh:
        found = _read(cache, key)
        if found is not None:
            return Exported(found, "cache")
    model = export_onnx(encoder, key.image_size, key.opset)
    if cache is None:
        return Exported(model, "exported (no cache folder)")
    try:
        _write(cache, key, model)
    except OSError as exc:
        log.warning("could not cache the ONNX export in %s: %s", cache, exc)
        return Exported(model, f"exported (not cached: {type(exc).__name__})")
    return Exported(model, "exported")


def _sidecar(key: ExportKey, model: bytes) -> dict[str, object]:
    return {**asdict(key), "onnx_sha256": hashlib.sha256(model).hexdigest()}


def _read(cache: Path, key: ExportKey) -> bytes | None:
    path = cache / f"{key.stem()}.onnx"
    try:
        meta = json.loads(path.with_suffix(".json").read_text())
        model = path.read_bytes()
    except (OSError, ValueError):
        return None
    if meta != _sidecar(key, model):  # another key, a torn or altered file: export again
        log.info("ONNX cache entry %s does not match its sidecar; exporting again", path.name)
        return None
    return model


def _write(cache: Path, key: ExportKey, model: bytes) -> None:
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"{key.stem()}.onnx"
    for target, data in (
        (path, model),
        (path.with_suffix(".json"), json.dumps(_sidecar(key, model)).encode()),
    ):
        staged = target.with_name(f".{target.name}.{uuid.uuid4().hex}")
        staged.write_bytes(data)
        os.replace(staged, target)


def default_cache() -> Path:
    """$XDG_CACHE_HOME/dpn/onnx, else ~/.cache/dpn/onnx."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dpn" / "onnx"
