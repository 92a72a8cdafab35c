"""Helpers of the compose test: one docker-compose project on the host's network, driven by subprocess."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import yaml

from tests.utils import net
from tests.utils.net import free_port

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "compose-test-token"


def _loopback_config() -> Any:
    spec = importlib.util.spec_from_file_location("loopback_config", ROOT / "deploy" / "loopback_config.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.loopback_config


loopback_config = _loopback_config()


def daemon_problem() -> str | None:
    """Why no container can run here (None: `docker info` answers and docker-compose exists)."""
    for tool in ("docker", "docker-compose"):
        if subprocess.run(["sh", "-c", f"command -v {tool}"], capture_output=True).returncode != 0:
            return f"{tool} is not installed (deploy/dockerd.sh installs it)"
    info = subprocess.run(["docker", "info"], capture_output=True, text=True, timeout=60)
    if info.returncode != 0:
        return f"no Docker daemon answers (deploy/dockerd.sh starts one): {info.stderr.strip()[-300:]}"
    return None


def wait_until(check: Callable[[], Any], what: str, timeout: float) -> Any:
    # Each check runs docker or an HTTP call against containers: twice a second is enough.
    return net.wait_until(check, what, timeout, poll_s=0.5)


class Stack:
    """docker-compose.yml + deploy/compose.loopback.yml under a project name and image tag of its own."""

    def __init__(self, project: str, folder: Path) -> None:
        self.project, self.folder = project, folder
        self.image = f"dpn-reward-test:{project}"
        self.http_ports = (free_port(), free_port())
        self.router_port = free_port()
        self.router = f"tcp/127.0.0.1:{self.router_port}"
        self.env = {
            **os.environ,
            "DPN_IMAGE": self.image,
            "DPN_HTTP_HOST": "127.0.0.1",
            "DPN_HTTP_PORT": str(self.http_ports[0]),
            "DPN_HTTP_PORT_B": str(self.http_ports[1]),
            "DPN_ROUTER_PORT": str(self.router_port),
            "DPN_ZENOH_ROUTER": self.router,
            "DPN_ADMIN_TOKEN": TOKEN,
            # The trainer at test scale: a tiny dataset and the tiny preset.
            "DPN_EPISODES": "16",
            "DPN_IMAGE_SIZE": "32",
            "DPN_PRESET": "tiny",
            "DPN_TRAIN_STEPS": "60",
            "DPN_RL_STEPS": "400",
            "DPN_SIM_WORKERS": "2",
            "COMPOSE_PROJECT_NAME": project,
        }
        self.urls = tuple(f"http://127.0.0.1:{port}" for port in self.http_ports)

    def compose(
        self, *args: str, timeout: float = 600, check: bool = True, env: dict[str, str] | None = None
    ) -> subprocess.CompletedProcess[str]:
        """`docker-compose ARGS` on the loopback stack, rendered under this call's variables."""
        full_env = {**self.env, **(env or {})}
        rendered = self.folder / "stack.yml"
        rendered.write_text(yaml.safe_dump(loopback_config(full_env), sort_keys=False))
        done = subprocess.run(
            ["docker-compose", "-p", self.project, "--project-directory", str(ROOT), "-f", str(rendered),
             "--profile", "replicas", *args],
            cwd=ROOT, env=full_env, capture_output=True, text=True, timeout=timeout,
        )  # fmt: skip
        if check and done.returncode != 0:
            raise AssertionError(
                f"docker-compose {' '.join(args)} exited {done.returncode}:\n{done.stderr[-3000:]}"
            )
        return done

    def docker(
        self, *args: str, timeout: float = 120, check: bool = True
    ) -> subprocess.CompletedProcess[str]:
        done = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)
        if check and done.returncode != 0:
            raise AssertionError(f"docker {' '.join(args)} exited {done.returncode}:\n{done.stderr[-2000:]}")
        return done

    def containers(self, service: str | None = None, all_states: bool = False) -> list[str]:
        filters = ["--filter", f"label=com.docker.compose.project={self.project}"]
        if service:
            filters += ["--filter", f"label=com.docker.compose.service={service}"]
        listed = self.docker("ps", "-q", *(["-a"] if all_states else []), *filters).stdout
        return listed.split()

    def leftovers(self) -> dict[str, list[str]]:
        """What the project left on the daemon: containers, volumes, the test image."""
        label = f"label=com.docker.compose.project={self.project}"
        volumes = self.docker("volume", "ls", "-q", "--filter", label).stdout.split()
        images = self.docker("images", "-q", self.image).stdout.split()
        return {"containers": self.containers(all_states=True), "volumes": volumes, "images": images}

    def health(self, service: str) -> str:
        (container,) = self.containers(service)
        state = json.loads(self.docker("inspect", container).stdout)[0]["State"]
        return str(state.get("Health", {}).get("Status", state["Status"]))

    def logs(self, *services: str, tail: int = 60) -> str:
        return self.compose("logs", "--no-color", "--tail", str(tail), *services, check=False).stdout


def get(url: str, **kwargs: Any) -> httpx.Response | None:
    try:
        return httpx.get(url, timeout=5, **kwargs)
    except httpx.TransportError:
        return None


def ready(url: str) -> bool:
    response = get(url + "/readyz")
    return response is not None and response.status_code == 200


def active(url: str, model: str = "reacher") -> int | None:
    response = get(f"{url}/v1/models/{model}")
    return None if response is None or response.status_code != 200 else response.json()["active"]


def metric_total(url: str, name: str, labels: dict[str, str]) -> float:
    """The sum of a Prometheus counter's samples that carry `labels`, from the service's /metrics."""
    from prometheus_client.parser import text_string_to_metric_families

    response = get(url + "/metrics")
    assert response is not None and response.status_code == 200
    total = 0.0
    for family in text_string_to_metric_families(response.text):
        for sample in family.samples:
            if sample.name == name and labels.items() <= sample.labels.items():
                total += sample.value
    return total


def png_images(n: int, size: int, seed: int) -> list[str]:
    import numpy as np

    from metric.wire import encode_png

    rng = np.random.default_rng(seed)
    return [encode_png(rng.integers(0, 256, (size, size, 3), dtype=np.uint8)) for _ in range(n)]
