"""Every setting of `dpn serve`: from the command line, else from a `DPN_*` environment variable."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import tyro
from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

CommaList = Annotated[list[str], NoDecode]


def _split(value: Any) -> Any:
    # DPN_MODEL=a,b reads better in a unit file than a JSON list.
    if isinstance(value, str):
        return [part.strip() for part in value.split(",") if part.strip()]
    return value


class Settings(BaseSettings):
    """Serve /embed and /reward over HTTP and Zenoh from a model repository."""

    model_config = SettingsConfigDict(env_prefix="DPN_", extra="ignore")

    repo: Path = Path("models")
    """Model repository (models/<name>/<version>/...) written by `dpn train`."""
    model: CommaList = Field(default_factory=list)
    """Model names to serve (default: every name in the repository); the first is the default model."""
    host: str = "127.0.0.1"
    """HTTP bind address (loopback by default: expose it deliberately)."""
    port: int = Field(default=8000, ge=0, le=65535)
    """HTTP port."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where encoders run; auto picks CUDA when present."""
    max_batch: int = Field(default=256, ge=1)
    """Most images in one request, and in one coalesced forward pass."""
    max_delay_ms: float = Field(default=2.0, ge=0)
    """How long the batcher waits for more requests once one has arrived."""
    max_body_bytes: int = Field(default=32 << 20, ge=1024)
    """Largest request body accepted (413 above, answered from the headers when they declare it)."""
    body_timeout_s: float = Field(default=30.0, gt=0)
    """Longest wait for the next piece of a request body (408 after): a stalled upload must not hold a slot."""
    max_queue_images: int = Field(default=4096, ge=1)
    """Most images waiting for a forward pass; requests beyond it get 503 at once (bounded memory)."""
    max_inflight: int = Field(default=256, ge=1)
    """Most /v1 inference requests (HTTP) or queries (Zenoh) in progress; more get 503 before their body is read."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """Forward-pass precision: bf16 autocast (fast on CPUs with AMX) for versions that stay within bf16_tolerance and are faster by bf16_min_speedup."""
    bf16_tolerance: float = Field(default=0.08, gt=0)
    """Largest |bf16 - fp32| of any embedding coordinate (in [-1, 1]) on the probe images for a version to run in bf16 (trained encoders measure 0.02-0.06; docs/benchmarks.md)."""
    bf16_min_speedup: float = Field(default=1.1, ge=0)
    """Least fp32/bf16 speed ratio, timed on the probe images at load, for a version to run in bf16 (0: accuracy only); CPUs without native bf16 run it 5-9x slower."""
    keep_versions: int = Field(default=2, ge=1)
    """Versions kept loaded per model (the active one included), for instant rollback and pinned requests."""
    pin_idle_s: float = Field(default=30.0, ge=0)
    """A version pinned by a request in this many seconds is not unloaded to load another pinned version (that pin gets 503)."""
    poll_interval_s: float = Field(default=5.0, ge=0)
    """How often the repository is checked for new versions (0: only on activate)."""
    goals_db: Path = Path("goals.sqlite")
    """SQLite file holding the registered goal images."""
    admin_token: Annotated[SecretStr | None, tyro.conf.Suppress] = None
    """Bearer token for admin calls; only from DPN_ADMIN_TOKEN (never argv, which `ps` shows). Unset: admin calls are refused."""
    admin_goal_writes: bool = False
    """Whether PUT/DELETE of goals also need the admin token."""
    zenoh: bool = True
    """Serve the Zenoh queryables too."""
    zenoh_mode: Literal["peer", "client", "router"] = "peer"
    """Zenoh session mode."""
    zenoh_listen: CommaList = Field(default_factory=list)
    """Zenoh endpoints to listen on, e.g. tcp/127.0.0.1:7447."""
    zenoh_connect: CommaList = Field(default_factory=list)
    """Zenoh endpoints to connect to."""
    zenoh_scouting: bool = True
    """Zenoh multicast scouting (turn off where multicast is unwanted, and in tests)."""
    zenoh_config: Path | None = None
    """Optional Zenoh JSON5 config file; the flags above override it."""
    namespace: str = "dpn"
    """Zenoh key prefix: <namespace>/embed, /reward, /models and /goals/{put,get,list,delete}."""
    zenoh_workers: int = Field(default=8, ge=1)
    """Threads answering Zenoh queries (each waits on the batcher, so several share a batch)."""
    inline_forward: bool = True
    """A Zenoh worker runs the pass itself when the batcher is idle and its query is the only one (saves two hand-offs; with one torch thread only)."""
    torch_threads: int = Field(default=0, ge=0)
    """torch intra-op threads (0: torch's default)."""
    keep_freed_memory: bool = True
    """glibc: reuse freed activation memory instead of returning it to the kernel (metric/malloc.py)."""
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    """Log level of the service and uvicorn."""

    @field_validator("model", "zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _split_lists(cls, value: Any) -> Any:
        return _split(value)

    @field_validator("namespace")
    @classmethod
    def _check_namespace(cls, value: str) -> str:
        if not value or any(c in value for c in "*$?#") or value.startswith("/") or value.endswith("/"):
            raise ValueError("namespace must be a plain key expression such as 'dpn' or 'lab/dpn'")
        return value
