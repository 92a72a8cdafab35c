"""One SAC run of `dpn experiment`, as the experiment hands it to its subprocess: RUN_FOLDER/spec.json.

The experiment writes the spec (`SacRunSpec.write`), `python -m dpn.experiment_run RUN_FOLDER` reads it
back (`SacRunSpec.read`) and trains `clients.sac.Config` from it (`SacRunSpec.sac_config`); done.json
keeps a copy, and a run counts as done when that copy equals the spec the experiment would write now
(`SacRunSpec.is_done`). So the JSON layout below is what every finished run is matched on:
a key renamed or added here makes every earlier run look unfinished.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clients.sac_options import SacOptions
from dpn.experiment_plan import DONE, ORACLE, SPEC, write_json
from metric.reward import RewardTransform

if TYPE_CHECKING:
    from clients.sac import Config

# The spec's keys in the order spec.json lists them; the SAC options' keys come between them.
_HEAD = ("env", "task", "seed", "method", "model", "version", "weights_sha256", "reward", "zenoh_connect")
_TAIL_BEFORE_SAC = ("transport", "steps")
_SAC = tuple(f.name for f in dataclasses.fields(SacOptions))
_TRANSFORMS = ("reward_transform", "served_transform")  # a learned metric's only: the oracle has none


class SpecError(ValueError):
    """A spec.json that is not one SacRunSpec wrote: names the file and the keys at fault."""


@dataclass(frozen=True)
class SacRunSpec:
    """What one SAC run trains on and against (a row of the results table on one task with one seed)."""

    env: str
    """The env, as `dpn rl --env` takes it."""
    task: int
    """Fixed task index."""
    seed: int
    """Seed of SAC and the envs."""
    method: str
    """The learned metric rewarding it, or `oracle` (the env's own reward)."""
    model: str | None
    """Model name on the service (None: the oracle)."""
    version: int | None
    """Model version, pinned for the whole run (None: the oracle)."""
    weights_sha256: str | None
    """The version's weights: a retrained model under the same version number is another run."""
    reward: str
    """`dpn rl --reward`: 'zenoh', the service's URL, or 'env' (the oracle)."""
    zenoh_connect: tuple[str, ...]
    """The service's Zenoh endpoint (with reward 'zenoh')."""
    transport: str
    """zenoh, http or env: how the rewards came (not part of what makes two runs the same)."""
    steps: int
    """Env steps of the run."""
    sac: SacOptions
    """Update schedule and evaluation; flattened into the spec's top level in JSON."""
    image_size: int
    """Side of the frames the final rollout renders (the model's input size)."""
    reward_transform: RewardTransform | None = None
    """The reward transform asked of the service (None: the model's served one)."""
    served_transform: str | None = None
    """The model's served transform (the reward when none is asked for; None: the oracle)."""

    def to_dict(self) -> dict[str, Any]:
        """The spec.json record (the oracle's without the transform keys: its reward is the env's)."""
        record: dict[str, Any] = {} if self.method == ORACLE else {k: getattr(self, k) for k in _TRANSFORMS}
        record |= {k: getattr(self, k) for k in _HEAD} | {"zenoh_connect": list(self.zenoh_connect)}
        record |= {k: getattr(self, k) for k in _TAIL_BEFORE_SAC} | dataclasses.asdict(self.sac)
        return record | {"image_size": self.image_size}

    @classmethod
    def from_dict(cls, record: dict[str, Any], where: str = SPEC) -> SacRunSpec:
        """The spec of a to_dict() record; a key missing or unknown is a SpecError naming it."""
        if not isinstance(record, dict):
            raise SpecError(f"{where}: expected a JSON object, got {type(record).__name__}")
        expected = (*_HEAD, *_TAIL_BEFORE_SAC, *_SAC, "image_size")
        if record.get("method") != ORACLE:
            expected += _TRANSFORMS
        unknown = [k for k in record if k not in expected]
        missing = [k for k in expected if k not in record]
        if unknown or missing:
            problems = [f"unknown key {k!r}" for k in unknown] + [f"missing key {k!r}" for k in missing]
            raise SpecError(f"{where}: {', '.join(problems)} (a SAC run spec has {', '.join(expected)})")
        sac = SacOptions(**{k: record[k] for k in _SAC})
        own = {k: record[k] for k in (*_HEAD, *_TAIL_BEFORE_SAC, "image_size", *_TRANSFORMS) if k in record}
        parts: dict[str, Any] = {"zenoh_connect": tuple(record["zenoh_connect"]), "sac": sac}
        return cls(**own | parts)

    def write(self, folder: Path) -> None:
        write_json(folder / SPEC, self.to_dict())

    @classmethod
    def read(cls, folder: Path) -> SacRunSpec:
        path = folder / SPEC
        try:
            record = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise SpecError(f"{path}: {exc}") from exc
        return cls.from_dict(record, str(path))

    def is_done(self, folder: Path) -> bool:
        """Whether `folder` holds a finished run of this spec: its done.json has the same spec, the
        transport aside (the same rewards, whichever way they came)."""
        try:
            done = json.loads((folder / DONE).read_text())
        except (OSError, json.JSONDecodeError):
            return False
        return bool(_without_transport(done.get("spec", {})) == _without_transport(self.to_dict()))

    def sac_config(self, out: Path) -> Config:
        """`dpn rl`'s config for this run, writing into `out`, on one torch thread."""
        from clients.sac import Config

        return Config(
            env=self.env, task=self.task, reward=self.reward, model=self.model, version=self.version,
            steps=self.steps, seed=self.seed, reward_transform=self.reward_transform,
            zenoh_connect=list(self.zenoh_connect), torch_threads=1, out=out, **dataclasses.asdict(self.sac),
        )  # fmt: skip


def _without_transport(spec: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in spec.items() if k not in ("transport", "reward", "zenoh_connect")}
