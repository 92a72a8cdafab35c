"""Which model versions are loaded and which one answers, per model name.

A version is loaded with `metric.checkpoint.load_version` (manifest, sha256, architecture, weights),
then warmed up (a forward pass whose output must be finite and of the manifest's latent size) and
given the embeddings of every goal; only then does it become active, by one reference assignment.
A request takes its `ServedVersion` once, at the start, and keeps it to the end: a swap never
changes the version under a request, and an evicted version lives on until its last request ends.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from metric.checkpoint import (
    CheckpointError,
    Manifest,
    list_models,
    list_versions,
    load_version,
    version_path,
)
from service.errors import ServiceError
from service.goals import Goal, GoalStore
from service.metrics import Metrics
from service.settings import Settings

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

    def forward(self, images: np.ndarray, precision: str | None = None) -> np.ndarray:
        """uint8 [N, S, S, 3] -> float32 embeddings [N, D]; called from the batcher's worker thread."""
        if not images.flags.writeable:
            images = images.copy()  # torch refuses to wrap read-only memory (np.frombuffer of a body)
        bf16 = (precision or self.precision) == "bf16"
        with (
            torch.inference_mode(),
            torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16),
        ):
            batch = torch.from_numpy(images).to(self.device, non_blocking=True)
            return self.encoder(batch).float().cpu().numpy()

    def goal_embedding(self, goal: Goal) -> np.ndarray | None:
        cached = self._goal_cache.get(goal.goal_id)
        return cached[1] if cached is not None and cached[0] == goal.revision else None

    def cache_goal(self, goal: Goal, embedding: np.ndarray) -> None:
        embedding = np.array(embedding, dtype=np.float32)
        embedding.setflags(write=False)
        self._goal_cache[goal.goal_id] = (goal.revision, embedding)

    def forget_goal(self, goal_id: str) -> None:
        self._goal_cache.pop(goal_id, None)

    def embed_goals(self, goals: list[Goal], chunk: int) -> int:
        """Embed every goal of this version's image size, `chunk` at a time; returns how many."""
        fitting = [g for g in goals if g.image.shape[:2] == (self.image_size, self.image_size)]
        for start in range(0, len(fitting), chunk):
            part = fitting[start : start + chunk]
            embeddings = self.forward(np.stack([g.image for g in part]))
            for goal, embedding in zip(part, embeddings, strict=True):
                self.cache_goal(goal, embedding)
        return len(fitting)


@dataclass
class ModelState:
    """Versions of one model name: loaded (oldest activation first), active, refused, seen."""

    name: str
    loaded: dict[int, ServedVersion] = field(default_factory=dict)
    active: ServedVersion | None = None
    refused: dict[int, str] = field(default_factory=dict)
    seen: set[int] = field(default_factory=set)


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


class Registry:
    """Model states by name, the poller, and the one lock that serialises loads and switches."""

    def __init__(self, settings: Settings, goals: GoalStore, metrics: Metrics) -> None:
        self.settings = settings
        self.goals = goals
        self.metrics = metrics
        self.device = pick_device(settings.device)
        self._states: dict[str, ModelState] = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.started = threading.Event()  # set once the first scan of the repository is done
        self._recorded = goals.recorded_active()  # what was active before a restart

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Scan the repository in the background (so /healthz answers at once), then poll it."""
        self._thread = threading.Thread(target=self._run, name="dpn-registry", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)

    def _run(self) -> None:
        try:
            self.refresh()
        finally:
            self.started.set()
        interval = self.settings.poll_interval_s
        while interval > 0 and not self._stop.wait(interval):
            try:
                self.refresh()
            except Exception:  # the poller must outlive one bad scan (a vanished folder, a full disk)
                log.exception("scan of %s failed", self.settings.repo)

    # ------------------------------------------------------------ reads

    def names(self) -> list[str]:
        if self.settings.model:
            return list(self.settings.model)
        return sorted(self._states)

    def default_name(self) -> str | None:
        names = self.names()
        return names[0] if names else None

    def state(self, name: str) -> ModelState | None:
        return self._states.get(name)

    def ready(self) -> bool:
        """Every served name that has versions on disk has an active one, and at least one exists."""
        actives = [self._states[n].active for n in self.names() if n in self._states]
        return bool(actives) and any(a is not None for a in actives)

    def active_versions(self) -> list[ServedVersion]:
        return [s.active for s in self._states.values() if s.active is not None]

    def resolve(self, name: str | None, version: int | None) -> ServedVersion:
        """The version a request runs on: the active one of `name`, or a pinned loaded one."""
        name = name or self.default_name()
        if name is None:
            raise ServiceError(503, "no model is served yet: the repository has no model")
        state = self._states.get(name)
        if state is None or name not in self.names():
            raise ServiceError(404, f"unknown model {name!r}; served: {self.names()}")
        if version is None:
            active = state.active
            if active is None:
                raise ServiceError(503, f"model {name!r} has no active version yet")
            return active
        served = state.loaded.get(version)
        if served is not None:
            return served
        if version in state.refused:
            raise ServiceError(409, f"version {version} of {name!r} was refused: {state.refused[version]}")
        if version in list_versions(self.settings.repo, name):
            raise ServiceError(
                409,
                f"version {version} of {name!r} is not loaded (loaded: {sorted(state.loaded)}); "
                f"POST /v1/models/{name}/activate to load it",
            )
        raise ServiceError(404, f"model {name!r} has no version {version}")

    def describe(self, name: str) -> dict[str, Any]:
        state = self._states.get(name)
        if state is None or name not in self.names():
            raise ServiceError(404, f"unknown model {name!r}; served: {self.names()}")
        present = list_versions(self.settings.repo, name)
        versions = []
        for v in sorted(set(present) | set(state.loaded) | set(state.refused)):
            served = state.loaded.get(v)
            versions.append(
                {
                    "version": v,
                    "present": v in present,
                    "loaded": served is not None,
                    "active": state.active is not None and state.active.version == v,
                    "refused": state.refused.get(v),
                    "precision": served.precision if served else None,
                    "manifest": served.manifest.model_dump(mode="json") if served else None,
                }
            )
        return {"name": name, "active": state.active.version if state.active else None, "versions": versions}

    # ------------------------------------------------------------ writes

    def refresh(self) -> None:
        """Load and activate the newest good version of each name that has versions not yet seen."""
        names = self.settings.model or list_models(self.settings.repo)
        for name in names:
            with self._lock:
                state = self._states.setdefault(name, ModelState(name))
                if state.active is None and name in self._recorded:
                    self._restore(state, *self._recorded.pop(name))
                new = [v for v in list_versions(self.settings.repo, name) if v not in state.seen]
                # Newest first: a refused newest falls back to the one before it, and older ones
                # that appeared together are only recorded (ops can still activate them).
                for version in sorted(new, reverse=True):
                    if state.active is not None and version < state.active.version:
                        break
                    served = self._load(state, version)
                    if served is not None:
                        self._switch(state, served)
                        break
                state.seen.update(new)
                if new and state.active is not None:
                    self.goals.record_active(name, state.active.version, max(state.seen))

    def _restore(self, state: ModelState, version: int, seen_max: int) -> None:
        """After a restart: the recorded active version again, and versions it had seen stay seen."""
        present = list_versions(self.settings.repo, state.name)
        if version not in present:
            log.warning("%s: recorded active version %d is gone; taking the newest", state.name, version)
            return
        served = self._load(state, version)
        if served is None:
            state.seen.add(version)
            return  # refused now (altered on disk?): fall back to the newest good version
        self._switch(state, served)
        state.seen.update(v for v in present if v <= seen_max)
        log.info("%s: restored active version %d", state.name, version)

    def activate(self, name: str, version: int) -> ServedVersion:
        """Make `version` active (loading and verifying it first if needed); also the rollback path."""
        if name not in self.names():
            raise ServiceError(404, f"unknown model {name!r}; served: {self.names()}")
        with self._lock:
            state = self._states.setdefault(name, ModelState(name))
            served = state.loaded.get(version)
            if served is None:
                if version not in list_versions(self.settings.repo, name):
                    raise ServiceError(
                        404, f"model {name!r} has no version {version} in {self.settings.repo}"
                    )
                state.seen.add(version)
                served = self._load(state, version)
                if served is None:
                    raise ServiceError(
                        409, f"version {version} of {name!r} was refused: {state.refused[version]}"
                    )
            self._switch(state, served)
            return served

    def forget_goal(self, goal_id: str) -> None:
        for state in list(self._states.values()):
            for served in list(state.loaded.values()):
                served.forget_goal(goal_id)

    def _load(self, state: ModelState, version: int) -> ServedVersion | None:
        path = version_path(self.settings.repo, state.name, version)
        start = time.perf_counter()
        try:
            loaded = load_version(path, self.device)
            served = ServedVersion(state.name, version, loaded.encoder, loaded.manifest, self.device)
            self._warm_up(served)
            if self.settings.precision == "bf16":
                self._try_bf16(served)
            count = served.embed_goals(self.goals.all(), self.settings.max_batch)
        except CheckpointError as exc:
            self._refuse(state, version, str(exc))
            return None
        except Exception as exc:  # an unservable version must never take the service down
            self._refuse(state, version, f"{path}: {type(exc).__name__}: {exc}")
            return None
        state.refused.pop(version, None)
        log.info(
            "loaded %s version %d on %s in %.2fs (%d goals embedded)",
            state.name,
            version,
            self.device,
            time.perf_counter() - start,
            count,
        )
        return served

    def _warm_up(self, served: ServedVersion) -> None:
        size, dim = served.image_size, served.manifest.latent_dim
        for n in sorted({1, min(8, self.settings.max_batch)}):
            out = served.forward(np.zeros((n, size, size, 3), dtype=np.uint8))
            if out.shape != (n, dim):
                raise CheckpointError(f"warm-up output has shape {list(out.shape)}, expected {[n, dim]}")
            if not np.isfinite(out).all():
                raise CheckpointError("warm-up output holds NaN or infinity")

    def _try_bf16(self, served: ServedVersion) -> None:
        """Serve `served` in bf16 only if its embeddings of probe images stay within the tolerance."""
        size = served.image_size
        probes = [np.zeros((1, size, size, 3), np.uint8), bf16_probe_images(size)]
        goals = [g.image for g in self.goals.all()[:16] if g.image.shape[:2] == (size, size)]
        if goals:
            probes.append(np.stack(goals))
        batch = np.concatenate(probes)
        error = float(np.abs(served.forward(batch, "bf16") - served.forward(batch, "fp32")).max())
        tolerance = self.settings.bf16_tolerance
        if np.isfinite(error) and error <= tolerance:
            served.precision = "bf16"
            log.info("%s version %d: bf16 (max |bf16 - fp32| %.4f)", served.name, served.version, error)
        else:
            log.warning(
                "%s version %d stays in fp32: bf16 moves its embeddings by %.4f > bf16_tolerance %.4f",
                served.name,
                served.version,
                error,
                tolerance,
            )
        served.bf16_error = error

    def _refuse(self, state: ModelState, version: int, reason: str) -> None:
        state.refused[version] = reason
        self.metrics.refused.labels(state.name).inc()
        log.warning("refused %s version %d: %s", state.name, version, reason)

    def _switch(self, state: ModelState, served: ServedVersion) -> None:
        previous = state.active
        # Reinsert so the dict's order is activation order: the front is evicted first.
        state.loaded.pop(served.version, None)
        state.loaded[served.version] = served
        state.active = served  # the atomic switch: one reference assignment
        while len(state.loaded) > self.settings.keep_versions:
            oldest = next(iter(state.loaded))
            del state.loaded[oldest]
            log.info("unloaded %s version %d (keeping %d)", state.name, oldest, self.settings.keep_versions)
        if previous is not served:
            self.metrics.swaps.labels(state.name).inc()
            log.info(
                "%s: version %s -> %d active",
                state.name,
                previous.version if previous else None,
                served.version,
            )
        self.goals.record_active(state.name, served.version, max(state.seen | {served.version}))
        self.metrics.active_version.labels(state.name).set(served.version)
        self.metrics.loaded_versions.labels(state.name).set(len(state.loaded))
