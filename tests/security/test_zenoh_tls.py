"""The service's Zenoh queryables over mutual TLS on tls/127.0.0.1: a certificate of the deployment's CA
gets rewards; without one, with another CA's, or in plaintext, the link is refused before any query
reaches the service (its request counter does not move)."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from clients.core import RetryPolicy
from clients.results import Unavailable
from clients.zenoh_client import ZenohRewardClient
from metric.zenoh_config import ZenohMode, ZenohTLS, zenoh_config
from tests.security.conftest import PKI
from tests.utils.net import free_port, wait_until
from tests.utils.service import MODEL, Server, direct_rewards, images, make_repo, running, settings_for

pytestmark = pytest.mark.timeout(90)

ONCE = RetryPolicy(attempts=1)


def zenoh_requests(server: Server) -> float:
    """Every Zenoh query the service answered, whatever its key or status."""
    registry = server.app.state.service.metrics.registry
    return sum(
        sample.value
        for family in registry.collect()
        for sample in family.samples
        if sample.name == "dpn_requests_total" and sample.labels.get("transport") == "zenoh"
    )


@pytest.fixture(scope="module")
def secured(tmp_path_factory: pytest.TempPathFactory, pki: PKI) -> Iterator[tuple[Server, str]]:
    repo = make_repo(tmp_path_factory.mktemp("tls"), versions=1)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    service = pki.ids["dpn-service"]
    settings = settings_for(
        repo, zenoh=True, zenoh_listen=[endpoint], namespace="dpn",
        zenoh_tls_ca=service.ca, zenoh_tls_cert=service.cert, zenoh_tls_key=service.key,
    )  # fmt: skip
    with running(settings) as server:
        yield server, endpoint


def test_a_certificate_of_the_ca_gets_rewards(secured: tuple[Server, str], pki: PKI) -> None:
    server, endpoint = secured
    obs, goal = images(3, seed=1), images(1, seed=2)[0]
    with ZenohRewardClient([endpoint], model=MODEL, tls=pki.tls("dpn-sim-worker"), mode="client") as client:
        wait_until(client.ready, "the service's liveliness token over TLS")
        result = client.reward(obs, goal_image=goal)
    want_rewards, want_distances = direct_rewards(server.settings.repo, 1, obs, goal)
    assert result.version == 1
    np.testing.assert_allclose(result.distances, want_distances, rtol=1e-4)
    np.testing.assert_allclose(result.rewards, want_rewards, rtol=1e-4)


def _no_certificate(pki: PKI, mode: ZenohMode, endpoint: str) -> Any:
    """A TLS session that trusts our CA but shows no certificate of its own."""
    config = zenoh_config(mode, connect=[endpoint])
    config.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(pki.ca.path)}))
    return config


def _configs(pki: PKI, mode: ZenohMode, endpoint: str) -> dict[str, Any]:
    foreign = ZenohTLS(pki.foreign.ca, pki.foreign.cert, pki.foreign.key)
    return {
        "no certificate": _no_certificate(pki, mode, endpoint),
        "another CA's certificate": zenoh_config(mode, connect=[endpoint], tls=foreign),
        "plaintext": zenoh_config(mode, connect=["tcp/" + endpoint.split("/", 1)[1]]),
    }


CASES = ["no certificate", "another CA's certificate", "plaintext"]


@pytest.mark.parametrize("case", CASES)
def test_a_client_session_without_our_certificate_is_refused_at_the_link(
    secured: tuple[Server, str], pki: PKI, case: str
) -> None:
    """Client mode needs its router: the link is refused, so the session does not even open."""
    server, endpoint = secured
    before = zenoh_requests(server)
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(_configs(pki, "client", endpoint)[case])
    assert zenoh_requests(server) == before


@pytest.mark.parametrize("case", CASES)
def test_a_peer_without_our_certificate_gets_nothing(
    secured: tuple[Server, str], pki: PKI, case: str
) -> None:
    """A peer opens alone, sees no service and gets no reply, and the service hears of no query."""
    server, endpoint = secured
    before = zenoh_requests(server)
    with zenoh.open(_configs(pki, "peer", endpoint)[case]) as session:
        client = ZenohRewardClient(session=session, model=MODEL, timeout_s=2, retry=ONCE)
        assert not client.ready()
        with pytest.raises(Unavailable, match="no reward service answers"):
            client.reward(images(1), goal_image=images(1)[0])
        with pytest.raises(Unavailable):
            client.delete_goal("anything")
    assert zenoh_requests(server) == before


def test_with_tls_a_session_has_no_plaintext_listener(pki: PKI, tmp_path: Path) -> None:
    """Zenoh's peer default is a tcp/[::]:0 listener on every interface: a session with TLS has none,
    and refuses any endpoint that is not tls/."""
    config = zenoh_config("peer", connect=["tls/127.0.0.1:7447"], tls=pki.tls("dpn-sim-worker"))
    assert json.loads(config.get_json("listen/endpoints")) == []
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
    with pytest.raises(ValueError, match=re.escape("must be tls/<host>:<port>, got tcp/127.0.0.1:7447")):
        zenoh_config("peer", listen=["tcp/127.0.0.1:7447"], tls=pki.tls("dpn-sim-worker"))
    router_file = Path(__file__).parents[2] / "deploy" / "zenoh-router.json5"  # lists tcp/[::]:7447
    with pytest.raises(ValueError, match=r"got tcp/\[::\]:7447"):
        zenoh_config("router", config_file=router_file, tls=pki.tls("dpn-router"))
    with pytest.raises(ValueError, match="needs all three"):
        ZenohTLS.from_flags(pki.ca.path, None, None)
    with pytest.raises(ValueError, match="does not exist"):
        ZenohTLS.from_flags(pki.ca.path, tmp_path / "missing.pem", pki.ids["dpn-router"].key)
