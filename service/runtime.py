"""Which runtime runs a version's forward pass: torch (eager) or ONNX Runtime, chosen at load.

A version is exported to ONNX (metric/onnx_export.py, cached by its weights' sha256), and the
ONNX model is served only if, on the probe images (a black frame, structured scenes, registered
goals) and on one image alone, its embeddings are within `onnx_tolerance` of torch's; with
`--runtime auto` also only if it runs both the probe batch and one image at least
`onnx_min_speedup` times as fast as torch. Anything else (no onnxruntime, a failed export, a
disagreement, a slower pass, a CUDA device, bf16) serves torch, and the `RuntimeChoice` says why:
a version is never refused for its runtime (docs/service.md, "Runtime").

onnxruntime is imported only here, and only when a version is checked.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from metric.onnx_export import INPUT, OPSET, ExportError, ExportKey, cached_export

log = logging.getLogger("dpn.service")

NOT_INSTALLED = "onnxruntime not installed (pip install 'dpn-reward[onnx]')"


def onnxruntime_available() -> bool:
    """Whether onnxruntime imports (the `onnx` extra); imported here only, when a version is checked."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass(frozen=True)
class RuntimeChoice:
    """The runtime of one loaded version, why, and what was measured to decide it."""

    runtime: str
    """'torch' or 'onnx'."""
    reason: str
    """Why this runtime (and not the other)."""
    onnx_error: float | None = None
    """Largest |onnx - torch| of any embedding coordinate on the probe images, if compared."""
    torch_ms: float | None = None
    """torch's time for the probe batch (best of the timed rounds), if timed."""
    onnx_ms: float | None = None
    """ONNX Runtime's time for the same batch, if timed."""
    onnx_speedup: float | None = None
    """torch time over ONNX Runtime time: the smaller of the probe batch's and one image's, if timed."""
    onnx_source: str | None = None
    """Where the ONNX model came from: 'cache' or 'exported' (metric.onnx_export.Exported)."""


TORCH_ONLY = RuntimeChoice("torch", "--runtime torch")


class OnnxRunner:
    """One ONNX Runtime session on the CPU: uint8 [N, S, S, 3] -> float32 [N, D]."""

    def __init__(self, model: bytes, threads: int) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        # As many intra-op threads as torch has, so one runtime's pass never competes with the
        # other's threads; inter-op parallelism would start a second pool for a chain of ops.
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # ORT's pool threads spin between runs by default: on a small box they would take the
        # cores the event loop and Zenoh need while the service idles ("One model thread",
        # docs/benchmarks.md). With one thread there is no pool and this changes nothing.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.log_severity_level = 3
        self.session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])

    def __call__(self, images: np.ndarray) -> np.ndarray:
        # ORT only reads its input, so a read-only buffer (an npy body) needs no copy here.
        out: np.ndarray = self.session.run(None, {INPUT: np.ascontiguousarray(images)})[0]
        return out


@dataclass(frozen=True)
class RuntimeSettings:
    """What of the service's settings the choice needs."""

    runtime: str
    """'torch', 'onnx' or 'auto' (Settings.runtime)."""
    tolerance: float
    """Largest admitted |onnx - torch| per embedding coordinate."""
    min_speedup: float
    """Least torch/ONNX speed ratio for 'auto' to take ONNX Runtime."""
    cache: Path | None
    """The export cache folder (None: no cache)."""
    threads: int
    """ONNX Runtime intra-op threads: the service's torch threads."""
    opset: int = OPSET
    """ONNX opset of the export (pinned; metric.onnx_export.OPSET)."""


Forward = Callable[[np.ndarray], np.ndarray]
Runner = Callable[[Callable[[], Any]], Any]


def choose_runtime(
    encoder: torch.nn.Module,
    weights_sha256: str,
    image_size: int,
    torch_forward: Forward,
    probes: np.ndarray,
    settings: RuntimeSettings,
    on_model_thread: Runner = lambda fn: fn(),
) -> tuple[RuntimeChoice, OnnxRunner | None]:
    """Export, compare and time; the choice and, where ONNX Runtime serves, its runner.

    The export runs in the caller's thread (seconds, and no forward pass of a served version);
    the comparison and timing passes run through `on_model_thread`, each its own turn."""
    if settings.runtime == "torch":
        return TORCH_ONLY, None
    if not onnxruntime_available():
        return RuntimeChoice("torch", NOT_INSTALLED), None
    key = ExportKey(weights_sha256, image_size, settings.opset)
    # A cached file that fails its check is not trusted: the second round exports afresh (and
    # writes the new file over it), then decides on that one.
    for refresh in (False, True):
        try:
            exported = cached_export(encoder, key, settings.cache, refresh=refresh)
        except ExportError as exc:
            return RuntimeChoice("torch", f"ONNX export failed: {exc}"), None
        cached = exported.source == "cache"
        try:
            # The session is built here (graph optimisation takes a while), the passes on the model thread.
            runner = OnnxRunner(exported.model, settings.threads)
            error = on_model_thread(partial(_compare, runner, torch_forward, probes))
        except Exception as exc:  # a model ONNX Runtime refuses is a reason, not a refusal
            if cached:
                log.warning(
                    "cached ONNX export %s does not run (%s); exporting again", key.stem(), _short(exc)
                )
                continue
            reason = f"ONNX Runtime could not run the export: {_short(exc)}"
            return RuntimeChoice("torch", reason, onnx_source=exported.source), None
        if not (np.isfinite(error) and error <= settings.tolerance):
            if cached:
                log.warning(
                    "cached ONNX export %s disagrees with torch by %.3g; exporting again", key.stem(), error
                )
                continue
            reason = f"ONNX disagrees with torch by {error:.3g} > onnx_tolerance {settings.tolerance:g}"
            return RuntimeChoice("torch", reason, onnx_error=error, onnx_source=exported.source), None
        torch_ms, onnx_ms, speedup = on_model_thread(partial(_speed, torch_forward, runner, probes))
        choice = _decide(settings, error, torch_ms, onnx_ms, speedup, exported.source)
        return choice, runner if choice.runtime == "onnx" else None
    raise AssertionError("unreachable: the second round never reads the cache")


def _compare(runner: OnnxRunner, torch_forward: Forward, probes: np.ndarray) -> float:
    """max |onnx - torch| over the probe batch and its first image alone (which also shows a graph
    whose batch size the export fixed)."""
    error = 0.0
    for batch in (probes, probes[:1]):
        got, want = runner(batch), torch_forward(batch)
        if got.shape != want.shape:
            raise ExportError(f"ONNX output has shape {list(got.shape)}, torch's {list(want.shape)}")
        error = max(error, float(np.abs(got - want).max()))
    return error


def _speed(
    torch_forward: Forward, runner: OnnxRunner, probes: np.ndarray, rounds: int = 3
) -> tuple[float, float, float]:
    """Best-of-`rounds` times (ms) of the probe batch under each runtime, alternating, and the speedup:
    the smaller of the probe batch's and one image's torch/onnx ratios (it must win at both)."""
    ratios = []
    times: dict[str, float] = {}
    for batch in (probes, probes[:1]):
        best = {"torch": float("inf"), "onnx": float("inf")}
        for _ in range(rounds):
            for name, fn in (("torch", torch_forward), ("onnx", runner)):
                start = time.perf_counter()
                fn(batch)
                best[name] = min(best[name], time.perf_counter() - start)
        ratios.append(best["torch"] / best["onnx"])
        times = times or {k: 1e3 * v for k, v in best.items()}
    return times["torch"], times["onnx"], min(ratios)


def _decide(
    settings: RuntimeSettings, error: float, torch_ms: float, onnx_ms: float, speedup: float, source: str
) -> RuntimeChoice:
    agrees = f"agrees with torch within {error:.2g}"
    if settings.runtime == "onnx":
        runtime, reason = "onnx", f"--runtime onnx: the ONNX export {agrees} (x{speedup:.2f} torch's speed)"
    elif speedup >= settings.min_speedup:
        runtime, reason = "onnx", f"auto: the ONNX export {agrees} and runs at x{speedup:.2f} torch's speed"
    else:
        runtime = "torch"
        reason = (
            f"auto: the ONNX export {agrees} but runs at x{speedup:.2f} torch's speed, below "
            f"onnx_min_speedup {settings.min_speedup:g}"
        )
    return RuntimeChoice(runtime, reason, error, torch_ms, onnx_ms, speedup, source)


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text[:300]}"
