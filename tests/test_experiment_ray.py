"""`dpn experiment --backend ray` on a real Ray cluster of one node, on loopback, with 2 CPUs.

One `ray start --head` for the module (Ray's start-up is slow); the experiments join it by
`--ray-address` from their own process, the pool tests from this one. The grid (2 methods x 2 seeds,
tiny sizes) runs on both backends from the same dataset and must give the same results table; the
pool's retries are checked by killing a task's subprocess, then its Ray worker, mid-run.
"""

from __future__ import annotations

import _thread
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from dpn.experiment_jobs import Job, JobPool
from tests.test_experiment import TINY, first_table

pytestmark = pytest.mark.timeout(300)

GRID = [*TINY, "--methods", "dpn,pixel", "--seeds", "0,1", "--no-oracle"]
# The local backend in a process that then checks it never imported ray.
LOCAL = "import sys; from dpn.experiment import main; code = main(sys.argv[1:]); assert 'ray' not in sys.modules; sys.exit(code)"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture(scope="module", autouse=True)
def auth_token(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """The cluster's token, in a file of the test's own (RAY_AUTH_TOKEN_PATH, inherited by every process).

    Ray 2.61 starts a head with token authentication only where a token exists, and `ray.init()` of a
    new local instance writes one to ~/.ray/auth_token: without this, the head works only on a machine
    where something else once made that file, and the tests would write it into the user's home.
    """
    path = tmp_path_factory.mktemp("ray-auth") / "auth_token"
    path.write_text(secrets.token_hex(32))  # the format `ray get-auth-token --generate` writes
    path.chmod(0o600)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("RAY_AUTH_TOKEN_PATH", str(path))
        yield


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A Ray head on 127.0.0.1 (2 CPUs, no dashboard), joined by this process; yields its address."""
    ray = pytest.importorskip("ray")  # the optional extra: imported here, not when tests are collected
    port = free_port()
    address = f"127.0.0.1:{port}"
    log = tmp_path_factory.mktemp("ray") / "ray-start.log"
    command = [
        str(Path(sys.executable).with_name("ray")), "start", "--head", "--block", "--port", str(port),
        "--node-ip-address", "127.0.0.1", "--num-cpus", "2", "--num-gpus", "0", "--include-dashboard", "false",
        "--object-store-memory", str(100 * 1024**2), "--disable-usage-stats",
    ]  # fmt: skip
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    with open(log, "wb") as out:
        head = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 120
        while True:
            assert head.poll() is None, log.read_text()
            try:
                ray.init(address=address, log_to_driver=False, configure_logging=False)
                break
            except ConnectionError:
                assert time.monotonic() < deadline, log.read_text()
                time.sleep(1)
        yield address
    finally:
        ray.shutdown()
        head.terminate()  # `ray start --block` stops the processes it started
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            head.kill()


def pool(retries: int, said: list[str]) -> JobPool:
    from dpn.experiment_ray import RayJobPool

    return RayJobPool("t", 2, 1.0, said.append, retries=retries)


def attempts_job(tmp_path: Path, name: str, sleep_first: int) -> Job:
    """A job that counts its attempts in a file and sleeps in the first `sleep_first` (to be killed)."""
    script = (
        "import pathlib, sys, time; m = pathlib.Path(sys.argv[1]); "
        "n = int(m.read_text()) + 1 if m.exists() else 1; m.write_text(str(n)); "
        f"time.sleep(120 if n <= {sleep_first} else 0)"
    )
    folder = tmp_path / name
    return Job(name, [sys.executable, "-c", script, str(folder / "count")], folder / "run.log", 1.0, None)


def wait_for(path: Path, text: str = "", timeout: float = 60.0) -> str:
    deadline = time.monotonic() + timeout
    while True:
        try:
            found = path.read_text()
            if text in found:
                return found
        except OSError:
            pass
        assert time.monotonic() < deadline, f"no {text!r} in {path}"
        time.sleep(0.2)


def read_pid(path: Path) -> int:
    """The pid in a pid file once it is written (not while the file is still empty)."""
    deadline = time.monotonic() + 60
    while True:
        try:
            return int(path.read_text())
        except (OSError, ValueError):
            assert time.monotonic() < deadline, f"no pid in {path}"
            time.sleep(0.2)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"


def test_a_killed_run_and_a_killed_worker_are_retried_and_a_failing_job_is_reported(
    cluster: str, tmp_path: Path
) -> None:
    from dpn.experiment_ray import pid_file

    killed = attempts_job(tmp_path, "killed", sleep_first=2)
    failing = Job(
        "failing", [sys.executable, "-c", "raise SystemExit(5)"], tmp_path / "f" / "run.log", 1, None
    )
    victims: list[int] = []

    def kill() -> None:
        count = killed.log.parent / "count"
        pid = read_pid(pid_file(killed.log))
        wait_for(count, "1")
        victims.append(pid)
        os.kill(pid, signal.SIGKILL)  # attempt 1: the run itself dies
        wait_for(count, "2")
        header = wait_for(killed.log, "== attempt 2").rsplit("== attempt 2", 1)[1]
        run_pid = read_pid(pid_file(killed.log))
        victims.append(run_pid)
        os.kill(
            int(header.split("ray worker pid ")[1].split(")")[0]), signal.SIGKILL
        )  # attempt 2: its worker

    killer = threading.Thread(target=kill)
    killer.start()
    said: list[str] = []
    finished = pool(2, said).run([killed, failing])
    killer.join(timeout=5)
    by_name = {job.name: job for job in finished}
    assert by_name["killed"].returncode == 0 and by_name["killed"].attempts == 3
    assert (killed.log.parent / "count").read_text() == "3"
    assert "the Ray task was lost" in killed.log.read_text()  # attempt 2's worker
    assert not any(alive(pid) for pid in victims)  # the run died with its worker
    # A job that fails every time: run 1 + 2 times, then reported by name; the other still finished.
    assert by_name["failing"].returncode == 5 and by_name["failing"].attempts == 3
    assert any(line.startswith("[t] FAILED (exit 5; see") and "failing" in line for line in said)
    assert sum("retrying" in line and "failing" in line for line in said) == 2


def test_ctrl_c_cancels_the_running_tasks_and_their_runs(cluster: str, tmp_path: Path) -> None:
    from dpn.experiment_ray import pid_file

    job = attempts_job(tmp_path, "long", sleep_first=1)
    pids: list[int] = []

    def interrupt() -> None:
        pids.append(read_pid(pid_file(job.log)))
        _thread.interrupt_main()

    # interrupt_main() calls whatever SIGINT handler is installed: an earlier test of the suite (or
    # ray.init) may have left its own, so this one sets Python's default, which raises here.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Thread(target=interrupt).start()
        with pytest.raises(KeyboardInterrupt):
            pool(0, []).run([job])
    finally:
        signal.signal(signal.SIGINT, previous)
    deadline = time.monotonic() + 30
    while alive(pids[0]):
        assert time.monotonic() < deadline, "the run outlived its cancelled task"
        time.sleep(0.2)


def run_dpn(code: list[str], argv: list[str]) -> tuple[subprocess.CompletedProcess[str], float]:
    start = time.monotonic()
    done = subprocess.run(
        [sys.executable, *code, *argv], capture_output=True, text=True, timeout=280,
        env=dict(os.environ, RAY_USAGE_STATS_ENABLED="0"),
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done, time.monotonic() - start


@pytest.fixture
def router(tmp_path: Path) -> Iterator[str]:
    """`dpn zenoh-router` on a loopback port: what the runs on other nodes would reach the service by."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open(tmp_path / "router.log", "wb") as log:
        process = subprocess.Popen(
            [sys.executable, "-m", "dpn", "zenoh-router", "--listen", endpoint], stdout=log, stderr=log
        )
    try:
        yield endpoint
    finally:
        process.terminate()
        process.wait(timeout=30)


# Four tiny experiments (two backends, then a resume of each): 220 s on a 2-core box under load 5.
@pytest.mark.timeout(600)
def test_the_grid_gives_the_local_backends_table_and_a_resumed_sweep_runs_nothing(
    cluster: str, router: str, tmp_path: Path
) -> None:
    local, ray_out = tmp_path / "local", tmp_path / "ray"
    _, local_s = run_dpn(["-c", LOCAL], [*GRID, "--out", str(local)])
    data = ["--data", str(local / "data" / "reacher")]
    ray_argv = [*GRID, *data, "--backend", "ray", "--ray-address", cluster, "--out", str(ray_out)]
    first, ray_s = run_dpn(["-m", "dpn", "experiment"], [*ray_argv, "--zenoh-router", router])
    print(f"\ngrid wall time: local {local_s:.0f} s, ray {ray_s:.0f} s (collect: local only)")
    assert "ray: 1 node(s), 2 CPUs" in first.stdout
    table = first_table((local / "results.md").read_text())
    assert [row[0] for row in table] == ["dpn", "pixel"]
    # The same numbers from rewards that came through the router, as runs on other nodes get them.
    assert first_table((ray_out / "results.md").read_text()) == table
    results = json.loads((ray_out / "results.json").read_text())
    assert len(results["runs"]) == 4 and results["config"]["backend"] == "ray"
    marks = {p: p.stat().st_mtime_ns for p in (ray_out / "runs").rglob("done.json")}
    assert len(marks) == 4
    assert {tuple(json.loads(p.read_text())["spec"]["zenoh_connect"]) for p in marks} == {(router,)}

    again, _ = run_dpn(["-m", "dpn", "experiment"], ray_argv)
    assert "4 planned, 4 already done, 0 to run" in again.stdout
    assert "] start " not in again.stdout and "ray:" not in again.stdout  # not even Ray was joined
    assert {p: p.stat().st_mtime_ns for p in marks} == marks
    stages = json.loads((ray_out / "timings.json").read_text())[-1]["stages"]
    assert stages["train"]["trained"] == [] and "sac" not in stages
    assert first_table((ray_out / "results.md").read_text()) == table


def test_ray_flags_name_themselves(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dpn.experiment import main

    assert main(["--ray-address", "auto", "--out", str(tmp_path)]) == 2
    assert "--ray-address: only with --backend ray" in capsys.readouterr().err
    assert main(["--zenoh-router", "tcp/10.0.0.5:7447", "--transport", "http", "--out", str(tmp_path)]) == 2
    assert "--zenoh-router: only with --transport zenoh" in capsys.readouterr().err
    assert main(["--zenoh-router", "10.0.0.5", "--out", str(tmp_path)]) == 2
    assert "--zenoh-router: '10.0.0.5' is not an endpoint" in capsys.readouterr().err
    assert main(["--backend", "ray", "--retries", "-1", "--out", str(tmp_path)]) == 2
    assert "--retries" in capsys.readouterr().err


JOIN = """
import signal, sys
from dpn.experiment_plan import ExperimentConfig, UsageError
from dpn.experiment_ray import connected

def mine(signum, frame):
    pass

signal.signal(signal.SIGTERM, mine)
with connected(ExperimentConfig(backend="ray", ray_address=sys.argv[1]), print):
    assert signal.getsignal(signal.SIGTERM) is mine
try:
    with connected(ExperimentConfig(backend="ray", ray_address=sys.argv[2]), print):
        pass
except UsageError as exc:
    print("usage:", exc)
"""


def test_joining_keeps_the_experiments_sigterm_handler_and_a_bad_address_is_a_usage_error(
    cluster: str,
) -> None:
    """ray.init installs its own SIGTERM handler (exit at once): `dpn experiment`'s, which cancels
    the tasks and exits 130, must be the one in force while the sweep runs."""
    nobody = f"127.0.0.1:{free_port()}"
    done = subprocess.run(
        [sys.executable, "-c", JOIN, cluster, nobody], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "ray: 1 node(s), 2 CPUs" in done.stdout
    assert f"usage: --ray-address: cannot join the Ray cluster at {nobody}: " in done.stdout


WRONG_TOKEN = """
import sys
from dpn.experiment_plan import ExperimentConfig, UsageError
from dpn.experiment_ray import connected

try:
    with connected(ExperimentConfig(backend="ray", ray_address=sys.argv[1]), print):
        print("joined")
except UsageError as exc:
    print("usage:", exc)
"""


def test_joining_with_another_clusters_token_is_a_usage_error(cluster: str, tmp_path: Path) -> None:
    wrong = tmp_path / "auth_token"
    wrong.write_text(secrets.token_hex(32))
    done = subprocess.run(
        [sys.executable, "-c", WRONG_TOKEN, cluster], capture_output=True, text=True, timeout=120,
        env=dict(os.environ, RAY_AUTH_TOKEN_PATH=str(wrong), RAY_USAGE_STATS_ENABLED="0"),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert "joined" not in done.stdout
    assert f"usage: --ray-address: cannot join the Ray cluster at {cluster}: " in done.stdout


def test_a_sac_run_tried_again_starts_from_its_spec_alone(tmp_path: Path) -> None:
    from dpn.experiment import start_over

    for name in ("spec.json", "run.log", "train.csv", "progress.txt", "run.log.pid", "tb/events"):
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text("x")
    start_over(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.log", "spec.json"]
