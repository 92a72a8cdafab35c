"""`dpn zenoh-router` routes between client sessions as zenohd does, and stops cleanly on SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest
import zenoh

from metric.zenoh_config import zenoh_config
from tests.utils.deploy import ROOT, free_port, wait_until

pytestmark = pytest.mark.timeout(60)


def test_two_clients_reach_each_other_only_through_the_router() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "dpn", "zenoh-router", "--config", str(ROOT / "deploy" / "zenoh-router.json5"),
         "--listen", endpoint],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        assert router.stdout is not None
        seen = [router.stdout.readline()]
        while "listening on" not in seen[-1]:  # a client that connects before the listener is refused
            assert seen[-1] or router.poll() is None, "".join(seen)
            seen.append(router.stdout.readline())
        assert endpoint in seen[-1]
        # Client mode: a client talks to its router only, never directly to another session.
        config = zenoh_config("client", connect=[endpoint], multicast_scouting=False)
        with zenoh.open(config) as answering, zenoh.open(config) as asking:
            queryable = answering.declare_queryable(
                "dpn/test/echo",
                lambda query: query.reply(query.key_expr, b"pong:" + bytes(query.payload or b"")),
            )
            token = answering.liveliness().declare_token("dpn/sim/router-test")

            def answered() -> list[bytes]:
                replies = asking.get("dpn/test/echo", payload=b"ping", timeout=2)
                return [bytes(r.ok.payload) for r in replies if r.ok is not None]

            assert wait_until(answered, "a reply through the router", timeout=20) == [b"pong:ping"]
            alive = [str(r.ok.key_expr) for r in asking.liveliness().get("dpn/sim/*", timeout=2) if r.ok]
            assert alive == ["dpn/sim/router-test"]
            token.undeclare()
            queryable.undeclare()
        router.send_signal(signal.SIGTERM)
        assert router.wait(timeout=20) == 0
        out = router.stdout.read()
        assert "zenoh router stopped" in out, out
    finally:
        if router.poll() is None:
            router.kill()
            router.wait()


def test_a_bad_endpoint_is_one_line_and_exit_1() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "dpn", "zenoh-router", "--listen", "127.0.0.1:7447"],
        cwd=ROOT, capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert done.returncode == 1
    assert (
        done.stderr.strip()
        == "dpn zenoh-router: Zenoh endpoint '127.0.0.1:7447' must look like tcp/127.0.0.1:7447"
    )
