"""The docker-compose stack for real: the image built offline here, every service in a container.

docker-compose.yml with deploy/compose.loopback.yml, under a project name and image tag of the test's
own: the containers use the host's network and loopback addresses only, the router is
`dpn zenoh-router` from the same image. Tests run in file order on one stack; the failover test
kills a replica, so it comes last, and the module's teardown checks that `docker-compose down -v
--rmi all` leaves nothing of the project behind. `make test-compose` runs this module (about ten
minutes, most of it the first image build); `make test` leaves it out.
"""

from __future__ import annotations

import os
import re
import subprocess
import threading
import time
from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from tests.utils.compose_stack import (
    ROOT,
    TOKEN,
    Stack,
    active,
    daemon_problem,
    get,
    metric_total,
    png_images,
    ready,
    wait_until,
)

pytestmark = [pytest.mark.compose, pytest.mark.timeout(2400)]
SIZE = 32  # the trainer's DPN_IMAGE_SIZE


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    problem = daemon_problem()
    if problem:
        pytest.skip(problem)
    stack = Stack(f"dpntest{os.getpid()}", tmp_path_factory.mktemp("compose"))
    start = time.monotonic()
    build = subprocess.run(
        [str(ROOT / "deploy" / "build.sh"), "--offline", "--tag", stack.image],
        capture_output=True, text=True, timeout=1800,
    )  # fmt: skip
    assert build.returncode == 0, build.stdout[-2000:] + build.stderr[-3000:]
    print(f"\nimage {stack.image} built in {time.monotonic() - start:.0f} s")
    try:
        start = time.monotonic()
        stack.compose("up", "-d", "serve", timeout=900)
        wait_until(lambda: ready(stack.urls[0]), "serve to be ready", timeout=300)
        print(f"router + trainer + serve up and ready in {time.monotonic() - start:.0f} s")
        yield stack
    finally:
        stack.compose("down", "-v", "--rmi", "all", "--remove-orphans", timeout=300, check=False)
        stack.docker("rmi", "-f", stack.image, check=False)


def reward(url: str, goal_id: str | None = None, seed: int = 0, **body: object) -> httpx.Response:
    payload: dict[str, object] = {"images": png_images(3, SIZE, seed), **body}
    if goal_id:
        payload["goal_id"] = goal_id
    else:
        payload["goal_image"] = png_images(1, SIZE, seed + 1000)[0]
    return httpx.post(f"{url}/v1/reward", json=payload, timeout=30)


def test_the_trainer_exports_a_version_into_the_models_volume(stack: Stack) -> None:
    (trainer,) = stack.containers("trainer", all_states=True)
    state = stack.docker(
        "inspect", "--format", "{{.State.Status}} {{.State.ExitCode}}", trainer
    ).stdout.split()
    assert state == ["exited", "0"], stack.logs("trainer")
    listed = stack.docker(
        "run", "--rm", "--network", "none", "-v", f"{stack.project}_models:/models:ro", stack.image,
        "ls", "/models/reacher/1",
    ).stdout.split()  # fmt: skip
    assert {"manifest.json", "encoder.safetensors"} <= set(listed), listed
    info = get(f"{stack.urls[0]}/v1/models/reacher")
    assert info is not None and info.status_code == 200
    assert info.json()["active"] == 1


def test_serve_answers_from_the_container_and_keeps_goals_over_a_restart(stack: Stack) -> None:
    url = stack.urls[0]
    # The compose health check itself, run inside the container: "starting" until its first pass,
    # which may come a few seconds after /readyz first answers 200.
    wait_until(lambda: stack.health("serve") == "healthy", "serve's health check to pass", timeout=120)
    answered = reward(url)
    assert answered.status_code == 200, answered.text
    assert answered.json()["version"] == 1 and len(answered.json()["rewards"]) == 3
    put = httpx.put(f"{url}/v1/goals/kept", json={"image": png_images(1, SIZE, 7)[0]}, timeout=30)
    assert put.status_code == 200, put.text
    before = reward(url, goal_id="kept", seed=3)
    assert before.status_code == 200, before.text
    stack.compose("restart", "serve", timeout=180)
    wait_until(lambda: ready(url), "serve to be ready after the restart", timeout=180)
    after = reward(url, goal_id="kept", seed=3)
    assert after.status_code == 200, after.text
    # Equal to the onnx_tolerance, not to the bit: `--runtime auto` times torch against ONNX Runtime
    # at every start, so the two starts may serve the version with different runtimes.
    assert after.json()["distances"] == pytest.approx(before.json()["distances"], rel=1e-4)


def test_sim_workers_and_sac_get_their_rewards_over_zenoh_through_the_router(stack: Stack) -> None:
    url = stack.urls[0]
    queries_before = metric_total(url, "dpn_requests_total", {"transport": "zenoh", "status": "200"})
    stack.compose("up", "-d", "--scale", "sim-worker=2", "sim-worker", timeout=300)
    wait_until(lambda: len(stack.containers("sim-worker")) == 2, "2 sim-worker containers", timeout=60)
    rl = stack.compose("run", "--rm", "--no-deps", "-T", "rl", timeout=900, check=False)
    out = rl.stdout + rl.stderr
    assert rl.returncode == 0, out[-3000:] + stack.logs("sim-worker")
    (final,) = re.findall(r"final true goal distance: ([0-9.]+) m after (\d+) steps", out)
    assert float(final[0]) >= 0 and int(final[1]) == 400
    print(f"SAC in the stack: final true distance {final[0]} m after {final[1]} steps")
    queries = (
        metric_total(url, "dpn_requests_total", {"transport": "zenoh", "status": "200"}) - queries_before
    )
    assert queries >= 400 / 8, f"only {queries} Zenoh queries reached the service"  # 8 envs, >= 1 per step


def test_ops_hot_swap_a_new_version_and_roll_back_with_the_token(stack: Stack) -> None:
    url = stack.urls[0]
    # Compose substitutes DPN_* into the commands: a retrain with other steps exports other weights.
    retrain = {"DPN_RETRAIN": "1", "DPN_TRAIN_STEPS": "80"}
    stack.compose("run", "--rm", "--no-deps", "-T", "trainer", timeout=600, env=retrain)
    wait_until(lambda: active(url) == 2, "the poller to activate version 2", timeout=120)
    swapped = reward(url).json()
    assert swapped["version"] == 2
    activate = f"{url}/v1/models/reacher/activate"
    refused = httpx.post(activate, json={"version": 1}, timeout=30)
    assert refused.status_code == 401, refused.text
    wrong = httpx.post(activate, json={"version": 1}, headers={"Authorization": "Bearer nope"}, timeout=30)
    assert wrong.status_code in (401, 403), wrong.text
    assert active(url) == 2
    back = httpx.post(activate, json={"version": 1}, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60)
    assert back.status_code == 200, back.text
    rolled_back = reward(url).json()
    assert rolled_back["version"] == 1 and rolled_back["distances"] != swapped["distances"]
    again = httpx.post(
        activate, json={"version": 2}, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60
    )
    assert again.status_code == 200 and reward(url).json()["version"] == 2


def test_killing_one_of_two_serve_replicas_under_load_loses_no_request(stack: Stack) -> None:
    from clients.http_client import RetryPolicy
    from clients.zenoh_client import ZenohRewardClient

    stack.compose("up", "-d", "--no-deps", "serve-b", timeout=300)
    wait_until(
        lambda: ready(stack.urls[1]) and active(stack.urls[1]) == 2, "serve-b on version 2", timeout=180
    )
    rng = np.random.default_rng(0)
    batches = [rng.integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8) for _ in range(60)]
    goal = rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    retry = RetryPolicy(backoff_s=0.05, max_backoff_s=0.5, deadline_s=60)
    results: dict[int, np.ndarray] = {}
    errors: list[BaseException] = []
    answered = threading.Semaphore(0)
    with ZenohRewardClient([stack.router], model="reacher", timeout_s=5, retry=retry) as client:
        expected = {i: client.reward(frames, goal_image=goal).distances for i, frames in enumerate(batches)}

        def load(part: int) -> None:
            for i in range(part, len(batches), 3):
                try:
                    results[i] = client.reward(batches[i], goal_image=goal).distances
                except BaseException as exc:  # reported by the test thread
                    errors.append(exc)
                    return
                answered.release()

        threads = [threading.Thread(target=load, args=(part,)) for part in range(3)]
        for thread in threads:
            thread.start()
        for _ in range(len(batches) // 3):  # a third answered: kill one replica mid-flight
            assert answered.acquire(timeout=60), f"load stalled before the kill: {errors}"
        stack.compose("kill", "serve", timeout=60)
        for thread in threads:
            thread.join(timeout=120)
    assert not errors, errors
    assert sorted(results) == list(range(len(batches)))  # nothing lost
    for i, distances in results.items():
        np.testing.assert_allclose(distances, expected[i], rtol=1e-4, atol=1e-5)
    assert ready(stack.urls[1]) and not ready(stack.urls[0])


def test_down_leaves_nothing_of_the_project_behind(stack: Stack) -> None:
    stack.compose("down", "-v", "--rmi", "all", "--remove-orphans", timeout=300)
    assert stack.leftovers() == {"containers": [], "volumes": [], "images": []}
