"""The README's curl examples run verbatim against a real running service."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from PIL import Image

from tests.utils.service import TOKEN, images, make_repo, running, settings_for

README = Path(__file__).resolve().parents[1] / "README.md"
MARKER = "<!-- curl examples: run verbatim by tests/test_readme_examples.py -->"


def curl_examples() -> list[str]:
    """The commands of the fenced bash block that follows the marker, one per example."""
    text = README.read_text()
    assert MARKER in text, "the README lost its tested curl examples"
    block = re.search(r"```bash\n(.*?)```", text[text.index(MARKER) :], re.S)
    assert block is not None
    lines = [line for line in block.group(1).splitlines() if line.strip() and not line.startswith("#")]
    return [c.strip() for c in "\n".join(lines).replace("\\\n", " ").split("\n")]


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_readme_curl_examples_run_verbatim(tmp_path: Path) -> None:
    repo = make_repo(tmp_path, versions=2)
    goal, obs = images(2, seed=5)
    Image.fromarray(goal).save(tmp_path / "goal.png")
    Image.fromarray(obs).save(tmp_path / "obs.png")
    commands = curl_examples()
    assert len(commands) == 4, commands
    with running(settings_for(repo)) as server:
        env = {"PATH": "/usr/bin:/bin", "DPN_URL": server.url, "DPN_ADMIN_TOKEN": TOKEN}
        replies = []
        for command in commands:
            done = subprocess.run(
                ["bash", "-c", "set -euo pipefail\n" + command],
                cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            assert done.returncode == 0, (command, done.stderr)
            replies.append(json.loads(done.stdout))
    goal, embedded, rewarded, activated = replies
    assert goal["goal_id"] == "my-goal"
    assert len(embedded["embeddings"]) == 1 and len(embedded["embeddings"][0]) == 16
    assert rewarded["rewards"][0] <= -1.0 and rewarded["distances"][0] >= 0.0
    assert activated["active"] == 1 and rewarded["version"] == 2
