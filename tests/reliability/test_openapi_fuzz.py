"""`schemathesis run --checks all` against the live server's own OpenAPI, as an operator would run it.

Every check schemathesis has runs (no 5xx, replies that conform to the declared schemas, status
codes and headers, schema-violating requests rejected, schema-valid ones accepted, undeclared
methods answered 405 with a true `Allow`, auth enforced where declared, ...), over its coverage,
fuzzing and stateful phases. tests/reliability/schemathesis.toml says how the service differs from
schemathesis's defaults, and why (real images via schemathesis_hooks.py; 413 is a rejection).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.utils.service import TOKEN, images, make_repo, pngs, running, settings_for

pytest.importorskip("schemathesis")

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "tests" / "reliability" / "schemathesis.toml"
HOOKS = ROOT / "tests" / "reliability" / "schemathesis_hooks.py"
EXAMPLES = 30  # per operation and phase: ~900 requests in all, about 20 s on two cores


def served(metrics: str, endpoint: str, status: str) -> float:
    pattern = (
        rf'dpn_requests_total{{endpoint="{re.escape(endpoint)}",status="{status}",transport="http"}} (\S+)'
    )
    return sum(float(found) for found in re.findall(pattern, metrics))


def test_schemathesis_with_every_check_finds_nothing(tmp_path: Path) -> None:
    repo = make_repo(tmp_path, versions=2)
    # Goal writes need the token here, so ignored_auth probes them as well as activate.
    with running(settings_for(repo, admin_goal_writes=True)) as server:
        with server.client() as client:
            # The id schemathesis_hooks.py names in an npy reward request that named no goal.
            r = client.put("/v1/goals/known", json={"image": pngs(images(1))[0]}, headers=server.admin())
            assert r.status_code == 200, r.text
        # Run from tmp_path, where schemathesis keeps its cache (.schemathesis/): the config names
        # its hooks file relative to the repository root, so the copy names it in full.
        config = tmp_path / "schemathesis.toml"
        config.write_text(CONFIG.read_text().replace(f'"{HOOKS.relative_to(ROOT)}"', f'"{HOOKS}"'))
        assert str(HOOKS) in config.read_text()
        command = [
            str(Path(sys.executable).parent / "schemathesis"),
            "--config-file", str(config),
            "run", f"{server.url}/openapi.json",
            "--checks", "all",
            "-H", f"Authorization: Bearer {TOKEN}",
            "--max-examples", str(EXAMPLES),
            "--seed", "20",  # the same requests every run: a failure here is one to reproduce
            "--workers", "1",
        ]  # fmt: skip
        env = {**os.environ, "DPN_FUZZ_IMAGE_SIZE": str(images(1).shape[1]), "NO_COLOR": "1"}
        done = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
        output = done.stdout + done.stderr
        with server.client() as client:
            assert client.get("/readyz").status_code == 200
            metrics = client.get("/metrics").text
    assert done.returncode == 0, output[-6000:]
    assert "No issues found" in output, output[-3000:]
    generated = re.search(r"(\d+) generated", output)
    assert generated and int(generated.group(1)) >= 300, output[-2000:]
    # The hooks' images are real: generated requests were answered, not only refused.
    for endpoint in ("/v1/embed", "/v1/reward", "/v1/goals/{goal_id}"):
        assert served(metrics, endpoint, "200") >= 5, (endpoint, metrics)
    assert 'status="500"' not in metrics
