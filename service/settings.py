"""Every setting of `dpn serve`: from the command line, else from a `DPN_*` environment variable."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import tyro
from pydantic import Field, SecretStr, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from metric.zenoh_config import MULTICAST_SCOUTING, ZenohTLS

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
    runtime: Literal["torch", "onnx", "auto"] = "auto"
    """What runs the forward pass: torch; onnx (ONNX Runtime for every version whose ONNX export agrees with torch within onnx_tolerance on the probe images); auto (ONNX Runtime only where it is also faster by onnx_min_speedup). A version that fails either check is served by torch, with the reason in /v1/models."""
    onnx_tolerance: float = Field(default=1e-4, gt=0)
    """Largest |onnx - torch| of any embedding coordinate (in [-1, 1]) on the probe images for a version to run on ONNX Runtime (our encoders measure 3e-6 to 2e-5; docs/benchmarks.md)."""
    onnx_min_speedup: float = Field(default=1.05, ge=0)
    """Least torch/ONNX speed ratio, timed at load on the probe batch and on one image (the smaller counts), for --runtime auto to choose ONNX Runtime."""
    onnx_cache: Path | None = None
    """Folder of the exported ONNX files, named by the weights' sha256, opset and torch version (default: $XDG_CACHE_HOME/dpn/onnx or ~/.cache/dpn/onnx); a cached file is checked against torch at every load."""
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
    admin_goal_writes: bool | None = None
    """Whether PUT/DELETE of goals (HTTP and Zenoh) also need the admin token: set it (True) for shared deployments. Unset (None): on when the service listens beyond loopback (--host, or a --zenoh-listen endpoint, not on 127.0.0.1/localhost/::1), off otherwise; the service logs which."""
    zenoh: bool = True
    """Serve the Zenoh queryables too."""
    zenoh_mode: Literal["peer", "client", "router"] = "peer"
    """Zenoh session mode."""
    zenoh_listen: CommaList = Field(default_factory=list)
    """Zenoh endpoints to listen on, e.g. tcp/127.0.0.1:7447."""
    zenoh_connect: CommaList = Field(default_factory=list)
    """Zenoh endpoints to connect to."""
    zenoh_scouting: bool = MULTICAST_SCOUTING
    """Zenoh multicast scouting (off: talk to the endpoints named; on: find peers on a LAN)."""
    zenoh_config: Path | None = None
    """Optional Zenoh JSON5 config file; the flags above override it."""
    # Mutual TLS on every Zenoh link, mapped onto Zenoh's own TLS settings by metric.zenoh_config.ZenohTLS.
    zenoh_tls_ca: Path | None = None
    """CA certificate (PEM) for mutual TLS: with the two below, every Zenoh endpoint must be tls/<host>:<port> and the other side must show a certificate this CA signed."""
    zenoh_tls_cert: Path | None = None
    """The service's certificate (PEM), signed by that CA; its common name is its identity for a router's access control (deploy/zenoh-router-acl.json5)."""
    zenoh_tls_key: Annotated[Path | None, Field(validate_default=True)] = None
    """The private key (PEM) of the certificate; only the service's user should read it."""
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
    malloc_arenas: int = Field(default=1, ge=0)
    """glibc: most malloc arenas (0: glibc's default, 8 per core); one lets a pass on any thread reuse the memory the last pass freed (service/memory.py)."""
    ui: bool = True
    """Serve the browser console at /ui (--no-ui: off, /ui is a 404); it uses only the /v1 API."""
    inspect_data: Path | None = None
    """Dataset folder (dpn collect) whose held-out frames GET /v1/frames serves to the console's Inspect page."""
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    """Log level of the service and uvicorn."""

    @field_validator("model", "zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _split_lists(cls, value: Any) -> Any:
        return _split(value)

    @field_validator("zenoh_tls_key")
    @classmethod
    def _check_tls(cls, key: Path | None, info: ValidationInfo) -> Path | None:
        ZenohTLS.from_flags(info.data.get("zenoh_tls_ca"), info.data.get("zenoh_tls_cert"), key)
        return key

    def zenoh_tls(self) -> ZenohTLS | None:
        """The three TLS settings as one, or None without TLS."""
        return ZenohTLS.from_flags(self.zenoh_tls_ca, self.zenoh_tls_cert, self.zenoh_tls_key)

    @field_validator("namespace")
    @classmethod
    def _check_namespace(cls, value: str) -> str:
        if not value or any(c in value for c in "*$?#") or value.startswith("/") or value.endswith("/"):
            raise ValueError("namespace must be a plain key expression such as 'dpn' or 'lab/dpn'")
        return value
