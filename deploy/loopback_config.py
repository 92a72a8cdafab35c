"""Print docker-compose.yml + deploy/compose.loopback.yml merged, without the published ports.

Services on the host's network publish nothing (they bind the host's ports themselves), and Docker's
Python client behind Compose v1 refuses a host-network container that lists ports. An override
cannot remove a key of the base file in Compose v1 (v2 has `ports: !reset []`), so this renders the
merged file with `docker-compose config` under the current environment (DPN_* variables substituted)
and drops `ports` where `network_mode` is `host`:

    python deploy/loopback_config.py > /tmp/stack.yml
    docker-compose -p dpn --project-directory . -f /tmp/stack.yml up -d serve

tests/compose renders the file the same way before each docker-compose call.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
FILES = (ROOT / "docker-compose.yml", ROOT / "deploy" / "compose.loopback.yml")


def loopback_config(env: dict[str, str] | None = None, compose: str = "docker-compose") -> dict[str, Any]:
    """The merged stack as a dict, every host-network service without `ports`."""
    files = [arg for path in FILES for arg in ("-f", str(path))]
    done = subprocess.run(
        [compose, *files, "--profile", "replicas", "config"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    if done.returncode != 0:
        raise RuntimeError(f"{compose} config exited {done.returncode}: {done.stderr.strip()[-2000:]}")
    config: dict[str, Any] = yaml.safe_load(done.stdout)
    for service in config["services"].values():
        if service.get("network_mode") == "host":
            service.pop("ports", None)
    return config


def main(argv: list[str]) -> int:
    if argv:
        print(__doc__, file=sys.stderr)
        return 2
    try:
        config = loopback_config()
    except (RuntimeError, OSError) as exc:
        print(f"deploy/loopback_config.py: {exc}", file=sys.stderr)
        return 1
    sys.stdout.write(yaml.safe_dump(config, sort_keys=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
