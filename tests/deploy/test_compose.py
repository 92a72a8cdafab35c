"""docker-compose.yml checked without Docker: the commands it runs are real, mounts and ports agree,
and its health check passes against the real service (and fails before a model is ready)."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import re
import subprocess
import sys
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import pytest
import zenoh

from dpn.cli import main as cli_main
from dpn.cli import registry
from tests.utils.compose_parse import Invocation, container_ports, invocations, load, mount_for, mounts
from tests.utils.deploy import ROOT, Replica, add_version, free_port, wait_until

pytestmark = pytest.mark.timeout(180)

COMPOSE = load(ROOT / "docker-compose.yml")
GPU = load(ROOT / "deploy" / "compose.gpu.yml")
SERVICES: dict[str, Any] = COMPOSE["services"]
# Flags whose value is a path the command reads or writes: it must lie on a mounted volume.
PATH_FLAGS = ("--repo", "--data", "--out", "--goals-db")
ROUTER_ENDPOINT = re.compile(r"tcp/([\w.-]+):(\d+)")


def all_invocations() -> list[Invocation]:
    found = []
    for name, service in SERVICES.items():
        if "command" in service and name != "router":
            found += invocations(name, service["command"])
    found += invocations("serve (gpu)", GPU["services"]["serve"]["command"])
    return found


def help_text(invocation: Invocation) -> tuple[int, str]:
    """`--help` after the invocation's own arguments (argparse checks names and choices before it).

    Run in this process through the same entry points as the command line (`dpn.cli.main`, the
    script's `main`), so that torch and friends are imported once for all of them.
    """
    out = io.StringIO()
    if invocation.program == "dpn":
        entry = cli_main
    else:
        spec = importlib.util.spec_from_file_location("script", ROOT / invocation.program)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        entry = module.main
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            code = entry([*invocation.args, "--help"])
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return int(code or 0), out.getvalue()


@pytest.fixture(scope="module")
def helps() -> dict[Invocation, tuple[int, str]]:
    return {inv: help_text(inv) for inv in all_invocations()}


def test_every_service_runs_real_commands() -> None:
    assert set(SERVICES) >= {"router", "trainer", "serve", "sim-worker", "rl"}
    assert SERVICES["router"]["image"].startswith("eclipse/zenoh:")
    commands = registry()
    per_service = {name: [i.command for i in all_invocations() if i.service == name] for name in SERVICES}
    assert per_service["trainer"] == ["collect", "train"]
    assert per_service["serve"] == ["serve"]
    assert per_service["sim-worker"] == ["sim-worker"]
    assert per_service["rl"] == ["deploy/find_workers.py", "rl"]
    for invocation in all_invocations():
        if invocation.program == "dpn":
            assert invocation.command in commands, f"{invocation.service}: no `dpn {invocation.command}`"
        else:
            assert (ROOT / invocation.program).is_file(), (
                f"{invocation.service}: {invocation.program} missing"
            )


def test_every_flag_is_accepted(helps: dict[Invocation, tuple[int, str]]) -> None:
    for invocation, (code, text) in helps.items():
        where = f"{invocation.service}: {invocation.program} {' '.join(invocation.args)}"
        assert code == 0, f"{where}\n{text}"
        assert "usage:" in text, f"{where}: no help printed\n{text}"
        for flag in invocation.flags():
            assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", text), f"{where}: {flag} is unknown"


def test_paths_lie_on_volumes_and_the_repository_is_shared() -> None:
    declared = set(COMPOSE.get("volumes") or {})
    used = set()
    for name, service in SERVICES.items():
        for mount in mounts(service):
            if mount.named:
                assert mount.source in declared, f"{name}: volume {mount.source!r} is not declared"
                used.add(mount.source)
            else:
                assert (ROOT / mount.source).exists(), f"{name}: bind mount {mount.source} missing"
    assert used == declared, f"declared but unused volumes: {declared - used}"
    by_flag: dict[tuple[str, str], str] = {}
    for invocation in all_invocations():
        service = SERVICES[invocation.service.split(" ")[0]]
        for flag in PATH_FLAGS:
            value = invocation.flag(flag)
            if value is None:
                continue
            holder = mount_for(service, value)
            assert holder is not None and holder.named, (
                f"{invocation.service}: {flag} {value} is on no volume"
            )
            by_flag[(invocation.command, flag)] = f"{holder.source}:{value}"
            writes = (invocation.command, flag) != ("serve", "--repo")
            assert holder.read_only != writes, (
                f"{invocation.service}: {flag} {value} read-only={holder.read_only}"
            )
    # The trainer exports where the service reads, and trains on what it collected.
    assert by_flag[("train", "--repo")] == by_flag[("serve", "--repo")]
    assert by_flag[("train", "--data")] == by_flag[("collect", "--out")]
    assert by_flag[("serve", "--repo")].split(":")[0] in declared


def test_ports_endpoints_and_dependencies_agree() -> None:
    router_config = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh-router.json5"))
    assert router_config.get_json("mode") == '"router"'
    (listen,) = re.findall(r":(\d+)", router_config.get_json("listen/endpoints"))
    assert container_ports(SERVICES["router"]) == [int(listen)]
    serve = next(i for i in all_invocations() if i.service == "serve")
    assert container_ports(SERVICES["serve"]) == [int(serve.flag("--port") or 0)]
    assert serve.flag("--host") == "0.0.0.0", "a published port needs the service bound beyond loopback"
    for invocation in all_invocations():
        for host, port in ROUTER_ENDPOINT.findall(" ".join(invocation.args)):
            assert (host, port) == ("router", listen), f"{invocation.service}: tcp/{host}:{port}"
    # Everything but the router reaches the others through it.
    for name, service in SERVICES.items():
        if name != "router":
            text = " ".join(" ".join(i.args) for i in invocations(name, service["command"]))
            assert name == "trainer" or "tcp/router:" in text, f"{name} is not connected to the router"
        for dependency, spec in (service.get("depends_on") or {}).items():
            assert dependency in SERVICES, f"{name} depends on unknown {dependency}"
            condition = spec["condition"]
            if condition == "service_healthy":
                assert "healthcheck" in SERVICES[dependency], f"{dependency} has no health check"
            if condition == "service_completed_successfully":
                assert SERVICES[dependency].get("restart") == "no", f"{dependency} is not one-shot"
    assert set(GPU["services"]) <= set(SERVICES)


def test_nginx_example_retries_on_another_replica() -> None:
    text = (ROOT / "deploy" / "nginx.conf").read_text()
    servers = re.findall(r"^\s*server\s+([\w.]+:\d+)", text, re.MULTILINE)
    assert len(servers) >= 2 and len(set(servers)) == len(servers)
    (retry,) = re.findall(r"proxy_next_upstream\s+([^;]+);", text.split("location /v1/", 1)[1])[:1]
    assert {"error", "timeout", "http_503", "non_idempotent"} <= set(retry.split())
    # Bodies the service accepts (max_body_bytes, 32 MiB by default) must get through nginx.
    (size,) = re.findall(r"client_max_body_size\s+(\d+)m;", text)
    assert int(size) << 20 >= 32 << 20


def health_check_command(url: str) -> list[str]:
    test = SERVICES["serve"]["healthcheck"]["test"]
    assert test[0] == "CMD", "the health check runs without a shell (CMD form)"
    argv = [sys.executable if a == "python" else a for a in test[1:]]
    return [a.replace(HEALTH_URL, url) for a in argv]


HEALTH_URL = re.findall(r"http://[^'\"\s]+", " ".join(SERVICES["serve"]["healthcheck"]["test"]))[0]


def test_health_check_passes_only_once_the_real_service_is_ready(tmp_path: Path) -> None:
    parsed = urlparse(HEALTH_URL)
    assert parsed.path == "/readyz" and parsed.hostname in ("127.0.0.1", "localhost")
    serve = next(i for i in all_invocations() if i.service == "serve")
    assert str(parsed.port) == serve.flag("--port")
    # The compose command itself, with local paths and no router.
    local = {"--repo": str(tmp_path / "models"), "--goals-db": str(tmp_path / "goals.sqlite"),
             "--host": "127.0.0.1", "--poll-interval-s": "0.3", "--torch-threads": "1"}  # fmt: skip
    args: list[str] = []
    tokens = iter(serve.args[1:])
    for token in tokens:
        if token in local or token == "--port":
            next(tokens)
            args += [token, local[token]] if token in local else []
        elif token == "--zenoh-connect":
            next(tokens)
        else:
            args.append(token)
    port = free_port()
    replica = Replica([*args, "--no-zenoh", "--log-level", "warning"], port)
    url = f"http://127.0.0.1:{port}/readyz"
    try:
        wait_until(lambda: replica.get("/healthz") is not None, "dpn serve to answer", timeout=90)
        before = subprocess.run(health_check_command(url), capture_output=True, timeout=30)
        assert before.returncode != 0, "healthy with an empty repository"
        model = serve.flag("--model") or ""
        assert model == "reacher" and serve.flag("--name") is None
        trainer_name = next(i for i in all_invocations() if i.command == "train").flag("--name")
        assert trainer_name == model, "the trainer exports a name the service does not serve"
        add_version(tmp_path / "models", seed=0, name=model)
        wait_until(replica.ready, "the service to load the version", timeout=60)
        after = subprocess.run(health_check_command(url), capture_output=True, text=True, timeout=30)
        assert after.returncode == 0, after.stderr
    finally:
        replica.stop()
