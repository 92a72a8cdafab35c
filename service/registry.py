"""Which model versions are loaded and which one answers, per model name.

A version is loaded with `metric.checkpoint.load_version` (manifest, sha256, architecture, weights),
then warmed up (a forward pass whose output must be finite and of the manifest's latent size),
given its runtime (torch or ONNX Runtime: service/runtime.py, never a reason to refuse it) and the
embeddings of every goal; only then does it become active, by one reference assignment.
A request takes its `ServedVersion` once, at the start, and keeps it to the end: a swap never
changes the version under a request, and an evicted version lives on until its last request ends.

At most `keep_versions` versions of a model are loaded: the active one, the ones activated before
it (instant rollback) and ones loaded on demand for requests that pin a version present in the
repository (after a restart only the active one is loaded). A pinned load takes a free slot, or the
slot of the non-active version pinned least recently if no request pinned it for `pin_idle_s`;
otherwise it is refused with 503 (retry later), so a flood of pins to many versions costs
refusals, never more than `keep_versions` encoders or a load per request.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import torch

from metric.checkpoint import (
    CheckpointError,
    files_signature,
    list_models,
    list_versions,
    load_version,
    read_manifest,
    version_path,
)
from metric.onnx_export import default_cache
from service.echo import echo
from service.errors import ServiceError
from service.goals import GoalStore
from service.model_state import ModelState
from service.runtime import RuntimeSettings
from service.served import ServedVersion, bf16_probe_images, pick_device
from service.settings import Settings
from service.telemetry import Metrics

__all__ = ["ModelState", "Registry", "ServedVersion", "bf16_probe_images"]

log = logging.getLogger("dpn.service")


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
        # Where a version's warm-up and checks run: the batcher's thread once the app wires it
        # (Batcher.run: one thread for every forward pass), else the caller's.
        self.on_model_thread: Callable[[Callable[[], Any]], Any] = lambda fn: fn()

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
        """At least one served name has an active version (the others may still be loading or empty)."""
        actives = [self._states[n].active for n in self.names() if n in self._states]
        return bool(actives) and any(a is not None for a in actives)

    def active_versions(self) -> list[ServedVersion]:
        return [s.active for s in self._states.values() if s.active is not None]

    def resolve(self, name: str | None, version: int | None) -> ServedVersion:
        """The version a request runs on: the active one of `name`, or a pinned one (loaded if need be)."""
        state, served = self._resolve(name, version)
        if served is None:
            assert version is not None
            served = self._load_pinned(state, version)
        return served

    def resolve_loaded(self, name: str | None, version: int | None) -> ServedVersion | None:
        """`resolve` without loading: None where a pinned version must be loaded first (slow: callers
        on an event loop then call `resolve` in a thread). One read, so no unload can slip between."""
        return self._resolve(name, version)[1]

    def _resolve(self, name: str | None, version: int | None) -> tuple[ModelState, ServedVersion | None]:
        name = name or self.default_name()
        if name is None:
            raise ServiceError(503, "no model is served yet: the repository has no model")
        state = self._states.get(name)
        if state is None or name not in self.names():
            raise ServiceError(404, f"unknown model {echo(name)}; served: {self.names()}")
        if version is None:
            active = state.active
            if active is None:
                raise ServiceError(503, f"model {name!r} has no active version yet")
            return state, active
        served = state.loaded.get(version)
        if served is not None:
            served.last_pinned = time.monotonic()
        return state, served

    def _load_pinned(self, state: ModelState, version: int) -> ServedVersion:
        """Load a pinned version that is present but not loaded, into a free or idle slot."""
        name = state.name
        with self._lock:
            served = state.loaded.get(version)  # loaded by another request while this one waited
            if served is not None:
                return served
            if version in state.refused:
                raise ServiceError(
                    409, f"version {version} of {name!r} was refused: {state.refused[version]}"
                )
            if version not in list_versions(self.settings.repo, name):
                raise ServiceError(404, f"model {name!r} has no version {echo(version)}")
            victim = self._room_for_pin(state, version)
            # Not marked seen: a new version pinned before the poller saw it is still activated by it.
            served = self._load(state, version)
            if served is None:
                raise ServiceError(
                    409, f"version {version} of {name!r} was refused: {state.refused[version]}"
                )
            if victim is not None:
                del state.loaded[victim.version]
            served.last_pinned = time.monotonic()  # under the lock: no concurrent pin may evict it first
            state.loaded[version] = served
            self.metrics.loaded_versions.labels(name).set(len(state.loaded))
            log.info(
                "%s: loaded version %d for pinned requests%s",
                name,
                version,
                f" (unloaded version {victim.version})" if victim else "",
            )
            return served

    def _room_for_pin(self, state: ModelState, version: int) -> ServedVersion | None:
        """The version to unload for a pinned load (None: a slot is free); 409/503 if there is no room."""
        keep = self.settings.keep_versions
        if len(state.loaded) < keep:
            return None
        others = [v for v in state.loaded.values() if v is not state.active]
        if not others:
            raise ServiceError(
                409,
                f"version {version} of {state.name!r} is not loaded and keep_versions={keep} keeps only "
                "the active version: pin the active one, or raise keep_versions",
            )
        victim = min(others, key=lambda v: v.last_pinned)  # ties: the oldest activation
        idle = time.monotonic() - victim.last_pinned
        if idle < self.settings.pin_idle_s:
            busy = sorted(v.version for v in others)
            raise ServiceError(
                503,
                f"version {version} of {state.name!r} is not loaded and no slot is free: keep_versions={keep} "
                f"holds the active version {state.active.version if state.active else None} and versions "
                f"{busy}, pinned by requests in the last {self.settings.pin_idle_s:g} s (pin_idle_s); "
                "retry later, or raise keep_versions",
            )
        return victim

    def describe(self, name: str) -> dict[str, Any]:
        state = self._states.get(name)
        if state is None or name not in self.names():
            raise ServiceError(404, f"unknown model {echo(name)}; served: {self.names()}")
        present = list_versions(self.settings.repo, name)
        versions = []
        for v in sorted(set(present) | set(state.loaded) | set(state.refused)):
            served = state.loaded.get(v)
            manifest = served.manifest.model_dump(mode="json") if served else None
            if manifest is None and v in present and v not in state.refused:
                manifest = self._manifest_on_disk(name, v)
            versions.append(
                {
                    "version": v,
                    "present": v in present,
                    "loaded": served is not None,
                    "active": state.active is not None and state.active.version == v,
                    "refused": state.refused.get(v),
                    "precision": served.precision if served else None,
                    "bf16_error": served.bf16_error if served else None,
                    "bf16_speedup": served.bf16_speedup if served else None,
                    **(served.runtime_fields() if served else {"runtime": None}),
                    "manifest": manifest,
                }
            )
        return {"name": name, "active": state.active.version if state.active else None, "versions": versions}

    def _manifest_on_disk(self, name: str, version: int) -> dict[str, Any] | None:
        # Unverified (the weights are checked at load), but it tells a client the image size to
        # render at before its first pinned request loads the version.
        try:
            return read_manifest(version_path(self.settings.repo, name, version)).model_dump(mode="json")
        except CheckpointError:
            return None

    # ------------------------------------------------------------ writes

    def refresh(self) -> None:
        """Load and activate the newest good version of each name that has versions not yet seen."""
        names = self.settings.model or list_models(self.settings.repo)
        for name in names:
            with self._lock:
                state = self._states.setdefault(name, ModelState(name))
                if state.active is None and name in self._recorded:
                    self._restore(state, *self._recorded.pop(name))
                present = list_versions(self.settings.repo, name)
                if present:  # an empty listing may be a briefly unmounted repository: forget nothing
                    state.forget_changed(self.settings.repo, set(present))
                new = [v for v in present if v not in state.seen]
                # Newest first: a refused newest falls back to the one before it, and older ones
                # that appeared together are only recorded (ops can still activate them).
                for version in sorted(new, reverse=True):
                    if state.active is not None and version < state.active.version:
                        break
                    served = self._still_on_disk(state, version) or self._load(state, version)
                    if served is not None:
                        self._switch(state, served)
                        break
                state.seen.update(new)
                if new and state.active is not None:
                    self.goals.record_active(name, state.active.version, max(state.seen))

    def _still_on_disk(self, state: ModelState, version: int) -> ServedVersion | None:
        """A loaded version (pinned before the poller saw it), if its folder still holds those weights."""
        served = state.loaded.get(version)
        if served is None:
            return None
        on_disk = self._manifest_on_disk(state.name, version)
        return served if on_disk and on_disk["weights_sha256"] == served.manifest.weights_sha256 else None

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
            raise ServiceError(404, f"unknown model {echo(name)}; served: {self.names()}")
        with self._lock:
            state = self._states.setdefault(name, ModelState(name))
            # Loaded is not enough: a version removed from the repository is not to come back.
            if version not in list_versions(self.settings.repo, name):
                raise ServiceError(404, f"model {name!r} has no version {echo(version)}")
            served = self._still_on_disk(state, version)
            if served is None:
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
        # Before reading: files that change while they are read (a copy finishing) must differ
        # from what a refusal records, so that the poller looks again.
        files = files_signature(path)
        try:
            loaded = load_version(path, self.device)
            served = ServedVersion(state.name, version, loaded.encoder, loaded.manifest, self.device)
            count = self._verify(served)
        except CheckpointError as exc:
            self._refuse(state, version, str(exc), files)
            return None
        except Exception as exc:  # an unservable version must never take the service down
            # Named as <name>/<version>, like CheckpointError's reasons: the reason reaches clients,
            # and the server's folders (in an OSError's message, say) are none of their business.
            reason = f"{state.name}/{version}: {type(exc).__name__}: {exc}"
            self._refuse(state, version, reason.replace(str(self.settings.repo.resolve()), "<repo>"), files)
            return None
        state.refused.pop(version, None)
        state.refused_files.pop(version, None)
        log.info(
            "loaded %s version %d on %s in %.2fs (%d goals embedded)",
            state.name,
            version,
            self.device,
            time.perf_counter() - start,
            count,
        )
        return served

    def _verify(self, served: ServedVersion) -> int:
        """Warm up, choose the precision and the runtime, and embed the goals; returns how many
        goals it embedded.

        Each step (and each chunk of goals) is its own turn on the model thread, so that request
        passes go on in between instead of waiting for a whole load. The ONNX export runs in this
        thread (seconds, no served pass), its checks on the model thread (service/runtime.py)."""
        run, max_batch = self.on_model_thread, self.settings.max_batch
        run(lambda: served.warm_up(max_batch))
        goals = [g.image for g in self.goals.all()[:16]]
        if self.settings.precision == "bf16":
            tolerance, speedup = self.settings.bf16_tolerance, self.settings.bf16_min_speedup
            run(lambda: served.try_bf16(goals, tolerance, speedup))
        served.choose_runtime(goals, self.runtime_settings(), run)
        return served.embed_goals(self.goals.all(), max_batch, run)

    def runtime_settings(self) -> RuntimeSettings:
        s = self.settings
        # torch's thread count as the model thread sees it (torch_threads, else torch's default).
        threads = s.torch_threads or torch.get_num_threads()
        return RuntimeSettings(
            s.runtime, s.onnx_tolerance, s.onnx_min_speedup, s.onnx_cache or default_cache(), threads
        )

    def _refuse(self, state: ModelState, version: int, reason: str, files: tuple[Any, ...] = ()) -> None:
        state.refused[version] = reason
        state.refused_files[version] = files
        self.metrics.refused.labels(state.name).inc()
        log.warning("refused %s version %d: %s", state.name, version, reason)

    def _switch(self, state: ModelState, served: ServedVersion) -> None:
        previous = state.active
        # Reinsert so the dict's order is activation order: the front is evicted first.
        state.loaded.pop(served.version, None)
        state.loaded[served.version] = served
        state.active = served  # the atomic switch: one reference assignment
        while len(state.loaded) > self.settings.keep_versions:
            # Versions pinned recently stay (runs use them); ties go by activation order (min is stable).
            oldest = min((v for v in state.loaded.values() if v is not served), key=lambda v: v.last_pinned)
            del state.loaded[oldest.version]
            log.info(
                "unloaded %s version %d (keeping %d)", state.name, oldest.version, self.settings.keep_versions
            )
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
