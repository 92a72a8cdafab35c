"""`dpn serve` as users run it: a subprocess configured by flags and DPN_* variables."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from metric.wire import decode_frames, encode_frames
from service import serve
from tests.utils.service import MODEL, TOKEN, free_port, images, make_repo, pngs, wait_until, zenoh_peer


def test_dpn_serve_reads_flags_and_environment(tmp_path: Path) -> None:
    repo = make_repo(tmp_path)
    port, zport = free_port(), free_port()
    env = {**os.environ, "DPN_ADMIN_TOKEN": TOKEN, "DPN_MAX_BATCH": "4", "DPN_TORCH_THREADS": "1"}
    args = [
        sys.executable, "-m", "dpn", "serve", "--repo", str(repo), "--model", MODEL, "--port", str(port),
        "--goals-db", str(tmp_path / "goals.sqlite"), "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
        "--no-zenoh-scouting", "--namespace", "cli", "--log-level", "warning",
    ]  # fmt: skip
    proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"

    def ready() -> bool:
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        try:
            return httpx.get(f"{url}/readyz").status_code == 200
        except httpx.TransportError:
            return False

    try:
        wait_until(ready, "dpn serve to be ready", timeout=60)
        with httpx.Client(base_url=url) as client:
            r = client.post("/v1/embed", json={"images": pngs(images(5))})
            assert r.status_code == 413 and "max_batch 4" in r.json()["detail"]  # from DPN_MAX_BATCH
            r = client.post(
                f"/v1/models/{MODEL}/activate",
                json={"version": 1},
                headers={"Authorization": f"Bearer {TOKEN}"},
            )
            assert r.status_code == 200 and r.json()["active"] == 1
        session = zenoh_peer(f"tcp/127.0.0.1:{zport}")
        try:
            wait_until(
                lambda: list(session.liveliness().get("cli/service/*", timeout=2)), "the liveliness token"
            )
            (reply,) = list(session.get("cli/embed", payload=encode_frames(images(2)), timeout=20))
            assert decode_frames(reply.ok.payload.to_bytes())[0].shape == (2, 16)
        finally:
            session.close()
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
    # uvicorn shuts down gracefully on SIGTERM, then re-raises it: -15 is its clean exit.
    assert proc.returncode in (0, -15), out
    assert "Traceback" not in out, out


def test_a_bad_setting_is_named(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("DPN_MAX_BATCH", "zero")
    assert serve.main([]) == 2
    out = capsys.readouterr().out
    assert "max_batch" in out and "DPN_MAX_BATCH" in out


def test_every_setting_is_in_the_docs_table() -> None:
    from service.settings import Settings

    table = (Path(__file__).parents[2] / "docs" / "service.md").read_text()
    missing = [name for name in Settings.model_fields if f"| `DPN_{name.upper()}` |" not in table]
    assert not missing, f"docs/service.md's settings table lacks {missing}"
