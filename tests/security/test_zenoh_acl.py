"""deploy/zenoh-router-acl.json5 as shipped, on `dpn zenoh-router` over mutual TLS: the service, a
learner, a sim worker and an operator connect to the router in client mode, each with its own
certificate. Sim workers and learners get rewards and read goals; only the operator writes goals. A
worker's goal delete never reaches the service, and the learner's rewards keep flowing meanwhile."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np
import pytest

from clients.core import RetryPolicy
from clients.envs import goal_id_for, goal_image
from clients.results import Unavailable
from clients.sim_worker import Config, SimWorker
from clients.zenoh_client import ZenohRewardClient
from tests.security.conftest import PKI
from tests.security.test_zenoh_tls import zenoh_requests
from tests.utils.deploy import ROOT
from tests.utils.net import free_port, wait_until
from tests.utils.service import MODEL, SIZE, TOKEN, Server, images, make_repo, running, settings_for

pytestmark = pytest.mark.timeout(120)

ACL = ROOT / "deploy" / "zenoh-router-acl.json5"
ONCE = RetryPolicy(attempts=1)


class Deployment(NamedTuple):
    server: Server
    endpoint: str
    pki: PKI

    def client(self, role: str, **kwargs: Any) -> ZenohRewardClient:
        return ZenohRewardClient(
            [self.endpoint],
            model=MODEL,
            tls=self.pki.tls(role),
            mode="client",
            **kwargs,
        )


def start_router(pki: PKI, endpoint: str, *connect: str) -> subprocess.Popen[str]:
    router = subprocess.Popen(
        [sys.executable, "-m", "dpn", "zenoh-router", "--config", str(ACL), "--listen", endpoint,
         *(f"--connect={e}" for e in connect), *pki.ids["dpn-router"].flags()],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    assert router.stdout is not None
    seen = [router.stdout.readline()]
    while "listening on" not in seen[-1]:  # a session that connects before the listener is refused
        assert seen[-1] or router.poll() is None, "".join(seen)
        seen.append(router.stdout.readline())
    return router


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory, pki: PKI) -> Iterator[Deployment]:
    repo = make_repo(tmp_path_factory.mktemp("acl"), versions=1)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = start_router(pki, endpoint)
    service = pki.ids["dpn-service"]
    # Goal writes without the token on the service itself: what stops a worker here is the router.
    settings = settings_for(
        repo, zenoh=True, zenoh_mode="client", zenoh_connect=[endpoint], namespace="dpn",
        admin_goal_writes=False, zenoh_tls_ca=service.ca, zenoh_tls_cert=service.cert,
        zenoh_tls_key=service.key,
    )  # fmt: skip
    try:
        with running(settings) as server:
            yield Deployment(server, endpoint, pki)
    finally:
        router.terminate()
        router.wait(timeout=20)


def goals_answered(server: Server, endpoint: str) -> float:
    registry = server.app.state.service.metrics.registry
    return sum(
        sample.value
        for family in registry.collect()
        for sample in family.samples
        if sample.name == "dpn_requests_total" and sample.labels.get("endpoint") == endpoint
    )


def test_a_worker_cannot_delete_a_goal_while_rewards_flow_for_the_others(deployment: Deployment) -> None:
    server = deployment.server
    goal = images(1, seed=5)[0]
    with (
        deployment.client("dpn-ops", token=TOKEN) as ops,
        deployment.client("dpn-learner") as learner,
        deployment.client("dpn-sim-worker", token=TOKEN, timeout_s=2, retry=ONCE) as worker,
    ):
        wait_until(ops.ready, "the service behind the router")
        ops.put_goal("shared", goal)
        rewards: list[float] = []
        failures: list[BaseException] = []
        stop = threading.Event()

        def learn() -> None:
            while not stop.is_set():
                try:
                    rewards.append(
                        float(learner.reward(images(2, seed=len(rewards)), goal_id="shared").rewards[0])
                    )
                except BaseException as exc:  # any failure fails the test
                    failures.append(exc)
                    return

        thread = threading.Thread(target=learn)
        thread.start()
        try:
            wait_until(lambda: len(rewards) >= 3, "the learner's first rewards")
            # The admin token does not help: the router denies this identity the key itself.
            with pytest.raises(Unavailable, match="may this identity send it"):
                worker.delete_goal("shared")
            with pytest.raises(Unavailable):
                worker.put_goal("shared", images(1, seed=6)[0])
            during = len(rewards)
            wait_until(lambda: len(rewards) >= during + 3, "rewards after the refused writes")
        finally:
            stop.set()
            thread.join(timeout=30)
        assert not failures, failures
        # What a worker may do: read the goal, ask for rewards.
        np.testing.assert_array_equal(worker.goal_image("shared"), goal)
        assert worker.reward(images(1), goal_id="shared").version == 1
        assert goals_answered(server, "goals/delete") == 0  # the delete never reached the service
        assert goals_answered(server, "goals/put") == 1  # the operator's
        assert ops.delete_goal("shared").goal_id == "shared"
        assert [g.goal_id for g in ops.goals()] == []


def test_a_certificate_of_the_ca_with_no_role_gets_nothing(deployment: Deployment) -> None:
    before = zenoh_requests(deployment.server)
    with deployment.client("stranger", timeout_s=2, retry=ONCE) as stranger:
        time.sleep(0.5)  # time to see the service's token, were it allowed to
        assert not stranger.ready()
        with pytest.raises(Unavailable):
            stranger.reward(images(1), goal_image=images(1)[0])
        with pytest.raises(Unavailable):
            stranger.models()
    assert zenoh_requests(deployment.server) == before


def test_through_a_second_machine_s_router_the_same_rules_hold(deployment: Deployment) -> None:
    """Router B (its own listener, connected to A as CN dpn-router) serves B's worker from A's service."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = start_router(deployment.pki, endpoint, deployment.endpoint)
    try:
        remote = deployment._replace(endpoint=endpoint)
        with (
            remote.client("dpn-sim-worker", timeout_s=2, retry=ONCE) as worker,
            remote.client("dpn-ops", token=TOKEN) as ops,
        ):
            wait_until(worker.ready, "the service's token through two routers")
            assert worker.reward(images(2), goal_image=images(1)[0]).version == 1
            ops.put_goal("far", images(1, seed=9)[0])
            with pytest.raises(Unavailable):
                worker.delete_goal("far")
            assert ops.delete_goal("far").goal_id == "far"
    finally:
        router.terminate()
        router.wait(timeout=20)


def test_a_sim_worker_steps_on_the_goal_an_operator_registered(deployment: Deployment) -> None:
    """A worker may not write its task's goal here: it starts once an operator has registered it."""
    identity = deployment.pki.ids["dpn-sim-worker"]
    config = Config(
        reward="zenoh", model=MODEL, zenoh_mode="client", zenoh_connect=[deployment.endpoint], retry_s=1,
        zenoh_tls_ca=identity.ca, zenoh_tls_cert=identity.cert, zenoh_tls_key=identity.key,
    )  # fmt: skip
    with pytest.raises(Unavailable, match="goals/put"):
        SimWorker(config)
    goal_id = goal_id_for(config.env, config.task, SIZE)
    with deployment.client("dpn-ops", token=TOKEN) as ops:
        ops.put_goal(goal_id, goal_image(config.env, config.task, SIZE))
        worker = SimWorker(config)
        try:
            worker.reset(seed=0)
            actions = np.zeros((1, *(worker.venv.action_space.shape or ())), np.float32)
            _, rewards, *_ = worker.step(actions)
            assert rewards.shape == (1,) and np.isfinite(rewards).all()
        finally:
            worker.close()
            ops.delete_goal(goal_id)
