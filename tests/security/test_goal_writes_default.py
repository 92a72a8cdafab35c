"""`admin_goal_writes` left unset is on where the service listens beyond loopback, with a log line
saying so, and off on loopback; set, it is what it says. The TLS settings come in all three or not at all."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

from clients.results import Unauthorized
from clients.zenoh_client import ZenohRewardClient
from metric.wire import encode_png
from service import serve
from service.app import decide_goal_writes
from tests.security.conftest import PKI
from tests.utils.deploy import ROOT
from tests.utils.net import free_port, wait_until
from tests.utils.service import TOKEN, images, make_repo, running, settings_for

pytestmark = pytest.mark.timeout(90)

LOOPBACK = "tcp/127.0.0.1:7447"
CASES = {
    # (host, zenoh listen endpoints, admin_goal_writes): whether goal writes then need the token
    "loopback only": ("127.0.0.1", [LOOPBACK], None, False),
    "localhost and ::1": ("localhost", ["tls/[::1]:7447"], None, False),
    "HTTP on every interface": ("0.0.0.0", [LOOPBACK], None, True),
    "HTTP on a LAN address": ("10.0.0.5", [], None, True),
    "zenoh on every interface": ("::1", ["tcp/[::]:7447"], None, True),
    "zenoh by host name": ("127.0.0.1", ["tls/router:7447"], None, True),
    "exposed but set off": ("0.0.0.0", [], False, False),
    "loopback but set on": ("127.0.0.1", [], True, True),
}


@pytest.mark.parametrize("case", list(CASES))
def test_goal_writes_need_the_token_by_default_beyond_loopback(
    case: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    host, listen, given, want = CASES[case]
    settings = settings_for(
        tmp_path / "models", host=host, zenoh=True, zenoh_listen=listen, admin_goal_writes=given
    )
    with caplog.at_level(logging.INFO, logger="dpn.service"):
        assert decide_goal_writes(settings).admin_goal_writes is want
    said = [r.getMessage() for r in caplog.records if "listens beyond loopback" in r.getMessage()]
    assert len(said) == (given is None and want)
    if said:
        assert "makes admin_goal_writes the default" in said[0] and (host in said[0] or listen[0] in said[0])


def test_a_service_bound_beyond_loopback_refuses_goal_writes_without_the_token(tmp_path: Path) -> None:
    """Over HTTP and Zenoh alike (the test server still binds 127.0.0.1: `host` only decides the default)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = settings_for(
        make_repo(tmp_path, versions=1), host="0.0.0.0", zenoh=True, zenoh_listen=[endpoint]
    )
    body = {"image": encode_png(images(1)[0])}
    with running(settings) as server, server.client() as http:
        assert http.put("/v1/goals/g", json=body).status_code == 401
        assert http.put("/v1/goals/g", json=body, headers=server.admin()).status_code == 200
        with ZenohRewardClient([endpoint]) as anonymous, ZenohRewardClient([endpoint], token=TOKEN) as admin:
            wait_until(anonymous.ready, "the service's token")
            with pytest.raises(Unauthorized):
                anonymous.delete_goal("g")
            assert admin.delete_goal("g").goal_id == "g"


def test_tls_settings_come_from_the_environment_all_three_or_none(
    pki: PKI, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    identity = pki.ids["dpn-service"]
    monkeypatch.setenv("DPN_ZENOH_TLS_CA", str(identity.ca))
    monkeypatch.setenv("DPN_ZENOH_TLS_CERT", str(identity.cert))
    monkeypatch.setenv("DPN_ZENOH_TLS_KEY", str(identity.key))
    tls = settings_for(Path("models")).zenoh_tls()
    assert tls is not None and (tls.ca, tls.cert, tls.key) == (identity.ca, identity.cert, identity.key)
    monkeypatch.delenv("DPN_ZENOH_TLS_KEY")
    assert serve.main([]) == 2
    out = capsys.readouterr().out
    assert "zenoh_tls_key" in out and "needs all three of --zenoh-tls-ca" in out, out


def test_the_router_refuses_a_plaintext_endpoint_with_tls_in_one_line(pki: PKI) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "dpn", "zenoh-router", "--listen", "tcp/127.0.0.1:7447", *pki.ids["dpn-router"].flags()],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 1, done.stderr
    assert done.stderr.strip() == (
        "dpn zenoh-router: with mutual TLS every Zenoh endpoint must be tls/<host>:<port>, got tcp/127.0.0.1:7447"
    )


def test_the_sim_worker_takes_the_same_tls_flags(pki: PKI) -> None:
    import tyro

    from clients.sim_worker import Config

    identity = pki.ids["dpn-sim-worker"]
    args = ["--zenoh-mode", "client", "--zenoh-connect", "tls/127.0.0.1:7447", *identity.flags()]
    config = tyro.cli(Config, args=args)
    tls = config.tls()
    assert config.zenoh_mode == "client" and tls is not None and tls.cert == identity.cert
