"""`ServedVersion`: one loaded, verified encoder version as requests use it; device and probe helpers."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
import torch
from torch import nn

from metric.checkpoint import CheckpointError, Manifest
from service.goals import Goal
from service.runtime import OnnxRunner, RuntimeChoice, RuntimeSettings, choose_runtime

log = logging.getLogger("dpn.service")


class ServedVersion:
    """One loaded, verified encoder version and the goal embeddings it computed."""

    def __init__(
        self,
        name: str,
        version: int,
        encoder: nn.Module,
        manifest: Manifest,
        device: torch.device,
        precision: str = "fp32",
    ) -> None:
        self.name = name
        self.version = version
        self.encoder = encoder
        self.manifest = manifest
        self.device = device
        self.precision = precision  # "fp32" or "bf16" (autocast); the registry decides at load
        self.image_size = manifest.input.image_size
        self.loaded_at = time.time()
        self._goal_cache: dict[str, tuple[int, np.ndarray]] = {}
        self.bf16_error: float | None = None  # max |bf16 - fp32| on the probe images, if measured
        self.bf16_speedup: float | None = None  # fp32 time / bf16 time of the probe batch, if measured
        self.runtime = "torch"  # or "onnx" (ONNX Runtime); the registry decides at load (service/runtime.py)
        self.runtime_choice: RuntimeChoice | None = None
        self._onnx: OnnxRunner | None = None
        # time.monotonic() of the last request that pinned this version (0: never). A version pinned
        # recently is not unloaded to make room for another pinned one (registry._room_for_pin).
        self.last_pinned = 0.0

    def forward(self, images: np.ndarray, precision: str | None = None) -> np.ndarray:
        """uint8 [N, S, S, 3] -> float32 embeddings [N, D]; called from the batcher's worker thread."""
        if self._onnx is not None and precision is None:
            return self._onnx(images)
        return self.torch_forward(images, precision)

    def torch_forward(self, images: np.ndarray, precision: str | None = None) -> np.ndarray:
        """`forward` in torch, whatever the runtime (the reference the ONNX model is checked against)."""
        if not images.flags.writeable:
            images = images.copy()  # torch refuses to wrap read-only memory (np.frombuffer of a body)
        bf16 = (precision or self.precision) == "bf16"
        with (
            torch.inference_mode(),
            torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16),
        ):
            batch = torch.from_numpy(images).to(self.device, non_blocking=True)
            return self.encoder(batch).float().cpu().numpy()

    def warm_up(self, max_batch: int) -> None:
        """A first pass at batch 1 and 8, whose output must be finite and of the manifest's size."""
        size, dim = self.image_size, self.manifest.latent_dim
        for n in sorted({1, min(8, max_batch)}):
            out = self.forward(np.zeros((n, size, size, 3), dtype=np.uint8))
            if out.shape != (n, dim):
                raise CheckpointError(f"warm-up output has shape {list(out.shape)}, expected {[n, dim]}")
            if not np.isfinite(out).all():
                raise CheckpointError("warm-up output holds NaN or infinity")

    def try_bf16(self, goal_images: list[np.ndarray], tolerance: float, min_speedup: float = 0.0) -> None:
        """Serve in bf16 only if the embeddings of probe images (and goals) stay within `tolerance`
        and bf16 runs the probe batch at least `min_speedup` times as fast as fp32 (0: no timing)."""
        batch = self.probe_images(goal_images)
        error = float(np.abs(self.forward(batch, "bf16") - self.forward(batch, "fp32")).max())
        self.bf16_error = error
        if not (np.isfinite(error) and error <= tolerance):
            log.warning(
                "%s version %d stays in fp32: bf16 moves its embeddings by %.4f > bf16_tolerance %.4f",
                self.name,
                self.version,
                error,
                tolerance,
            )
            return
        if min_speedup > 0:
            self.bf16_speedup = self._bf16_speedup(batch)
            if self.bf16_speedup < min_speedup:
                # Without AMX or AVX-512 BF16, autocast emulates bf16: 5-9x slower than fp32 on an
                # AVX2-only CPU (docs/benchmarks.md), the opposite of what the setting is for.
                log.warning(
                    "%s version %d stays in fp32: bf16 runs at %.2fx the speed of fp32 on this %s, "
                    "below bf16_min_speedup %.2f",
                    self.name,
                    self.version,
                    self.bf16_speedup,
                    self.device.type,
                    min_speedup,
                )
                return
        self.precision = "bf16"
        log.info("%s version %d: bf16 (max |bf16 - fp32| %.4f)", self.name, self.version, error)

    def probe_images(self, goal_images: list[np.ndarray]) -> np.ndarray:
        """A black frame, structured scenes and the goals of this version's size: what checks run on."""
        size = self.image_size
        probes = [np.zeros((1, size, size, 3), np.uint8), bf16_probe_images(size)]
        fitting = [g for g in goal_images if g.shape[:2] == (size, size)]
        if fitting:
            probes.append(np.stack(fitting))
        return np.concatenate(probes)

    def choose_runtime(
        self,
        goal_images: list[np.ndarray],
        settings: RuntimeSettings,
        run: Callable[[Callable[[], Any]], Any] = lambda fn: fn(),
    ) -> RuntimeChoice:
        """Serve ONNX Runtime where service/runtime.py's checks admit it, else torch; `run` hands
        the check and timing passes to the model thread."""
        if self.device.type != "cpu":
            choice = RuntimeChoice(
                "torch", f"ONNX Runtime serves CPU versions only (device {self.device.type})"
            )
        elif self.precision == "bf16":
            choice = RuntimeChoice("torch", "bf16 autocast serves this version, and it runs in torch only")
        else:
            probes = self.probe_images(goal_images)
            sha = self.manifest.weights_sha256
            try:
                choice, self._onnx = choose_runtime(
                    self.encoder, sha, self.image_size, self.torch_forward, probes, settings, run
                )
            except Exception as exc:  # a runtime is a choice, never a reason to refuse the version
                log.exception("%s version %d: the ONNX check failed", self.name, self.version)
                choice, self._onnx = (
                    RuntimeChoice("torch", f"the ONNX check failed: {type(exc).__name__}: {exc}"),
                    None,
                )
        self.runtime, self.runtime_choice = choice.runtime, choice
        log.log(
            logging.INFO if choice.runtime == "onnx" or settings.runtime != "onnx" else logging.WARNING,
            "%s version %d runs on %s: %s",
            self.name,
            self.version,
            choice.runtime,
            choice.reason,
        )
        return choice

    def runtime_fields(self) -> dict[str, Any]:
        """/v1/models' runtime fields of this version (docs/service.md, "Runtime")."""
        choice = self.runtime_choice
        if choice is None:
            return {"runtime": self.runtime}
        probe_ms = None if choice.torch_ms is None else {"torch": choice.torch_ms, "onnx": choice.onnx_ms}
        return {
            "runtime": choice.runtime,
            "runtime_reason": choice.reason,
            "onnx_error": choice.onnx_error,
            "onnx_speedup": choice.onnx_speedup,
            "probe_ms": probe_ms,
            "onnx_source": choice.onnx_source,
        }

    def _bf16_speedup(self, batch: np.ndarray, rounds: int = 3, clearly_slower: float = 0.5) -> float:
        """fp32 over bf16 time of one pass on `batch`: the best of up to `rounds` alternating passes
        each (the accuracy check above warmed both). It stops after the first round when bf16 is
        below `clearly_slower` of fp32's speed: these passes hold the model thread, and requests wait."""
        best = {"fp32": float("inf"), "bf16": float("inf")}
        for _ in range(rounds):
            for precision in best:
                start = time.perf_counter()
                self.forward(batch, precision)
                best[precision] = min(best[precision], time.perf_counter() - start)
            if best["fp32"] / best["bf16"] < clearly_slower:
                break
        return best["fp32"] / best["bf16"]

    def goal_embedding(self, goal: Goal) -> np.ndarray | None:
        cached = self._goal_cache.get(goal.goal_id)
        return cached[1] if cached is not None and cached[0] == goal.revision else None

    def cache_goal(self, goal: Goal, embedding: np.ndarray) -> None:
        embedding = np.array(embedding, dtype=np.float32)
        embedding.setflags(write=False)
        self._goal_cache[goal.goal_id] = (goal.revision, embedding)

    def forget_goal(self, goal_id: str) -> None:
        self._goal_cache.pop(goal_id, None)

    def embed_goals(
        self, goals: list[Goal], chunk: int, run: Callable[[Callable[[], Any]], Any] = lambda fn: fn()
    ) -> int:
        """Embed every goal of this version's image size, `chunk` at a time (each pass through
        `run`: the registry hands it the model thread); returns how many."""
        fitting = [g for g in goals if g.image.shape[:2] == (self.image_size, self.image_size)]
        for start in range(0, len(fitting), chunk):
            part = fitting[start : start + chunk]
            embeddings = run(partial(self.forward, np.stack([g.image for g in part])))
            for goal, embedding in zip(part, embeddings, strict=True):
                self.cache_goal(goal, embedding)
        return len(fitting)


def bf16_probe_images(size: int, count: int = 8, seed: int = 0) -> np.ndarray:
    """Images with structure (smooth colour fields with a few bright blobs), like rendered scenes."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:size, 0:size] / size
    out = np.empty((count, size, size, 3), np.uint8)
    for i in range(count):
        base = rng.uniform(0, 255, 3) * (1 - 0.5 * ys[..., None]) + rng.uniform(-60, 60, 3) * xs[..., None]
        for _ in range(3):
            cy, cx, r = rng.uniform(0.1, 0.9), rng.uniform(0.1, 0.9), rng.uniform(0.04, 0.15)
            blob = ((ys - cy) ** 2 + (xs - cx) ** 2) < r * r
            base[blob] = rng.uniform(0, 255, 3)
        out[i] = np.clip(base, 0, 255).astype(np.uint8)
    return out


def pick_device(setting: str) -> torch.device:
    if setting == "cuda" or (setting == "auto" and torch.cuda.is_available()):
        # A reward must not depend on the card it ran on: TF32 convolutions shift feature points
        # by ~1e-3, which the exponential in the reward magnifies. Full float32 it is.
        torch.backends.cudnn.allow_tf32 = False
        torch.backends.cuda.matmul.allow_tf32 = False
        return torch.device("cuda")
    return torch.device("cpu")
