"""The stage ETA of `dpn experiment`/`dpn demo` progress lines: from each job's own pace, not a stage rate.

`stage_eta` is a function of numbers, so these cases need no subprocesses or sleeps; the status line is
checked on real `Job` objects whose progress is a plain function.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

from dpn.experiment_plan import Job, JobPool, JobState, _duration, stage_eta


def running(kind: str, total: float, progress: float, elapsed: float) -> JobState:
    return JobState(kind, total, progress, elapsed)


def finished(kind: str, total: float, seconds: float) -> JobState:
    return JobState(kind, total, total, seconds, finished=True)


def waiting(kind: str, total: float) -> JobState:
    return JobState(kind, total, 0.0, None)


def test_demo_train_stage_is_the_slow_jobs_time_left_not_a_rate_inflated_by_the_quick_one() -> None:
    # `make demo` at 90 s: dpn at 1250/3000, pixel did its 3000 units in 2 s. The old stage-wide rate,
    # 4250 units / 90 s, promised (6000 - 4250) / 47.2 = 37 s; dpn alone needs 1750 * 90/1250 = 126 s.
    jobs = [finished("pixel", 3000, 2.0), running("dpn", 3000, 1250, 90.0)]
    assert stage_eta(jobs, width=2) == pytest.approx(126.0)


def test_waiting_runs_take_their_own_kinds_pace_on_the_first_free_slot() -> None:
    # SAC, 2 at a time: oracle runs go at 0.01 s/step, dpn runs at 0.05 s/step (service calls).
    jobs = [
        finished("oracle", 1000, 10.0),
        running("dpn", 1000, 400, 20.0),  # 600 left at 0.05: ends at 30
        running("oracle", 1000, 500, 5.0),  # 500 left at 0.01: ends at 5
        waiting("dpn", 1000),  # on the oracle's slot at 5, 1000 at 0.05: ends at 55
        waiting("oracle", 1000),  # on the first dpn's slot at 30, 1000 at 0.01: ends at 40
    ]
    assert stage_eta(jobs, width=2) == pytest.approx(55.0)


@pytest.mark.parametrize(("width", "eta"), [(1, 30 + 10 + 50), (2, 10 + 50), (3, 50)])
def test_the_width_sets_how_much_of_the_waiting_work_overlaps(width: int, eta: float) -> None:
    jobs = [
        finished("oracle", 1000, 10.0),  # 0.01 s/step
        running("dpn", 1000, 400, 20.0),  # 0.05 s/step: 30 s left
        waiting("oracle", 1000),  # 10 s
        waiting("dpn", 1000),  # 50 s
    ]
    assert stage_eta(jobs, width) == pytest.approx(eta)


def test_a_kind_with_several_measured_jobs_takes_their_median_pace() -> None:
    jobs = [
        finished("dpn", 100, 10.0),  # 0.1 s/step
        finished("dpn", 100, 20.0),  # 0.2
        finished("dpn", 100, 90.0),  # 0.9: an outlier the median ignores
        waiting("dpn", 100),
    ]
    assert stage_eta(jobs, width=1) == pytest.approx(20.0)


def test_a_kind_not_measured_yet_falls_back_to_the_median_pace_of_every_job() -> None:
    jobs = [
        finished("pixel", 100, 1.0),  # 0.01 s/step
        running("dpn", 100, 50, 5.0),  # 0.1: 5 s left
        finished("vae", 100, 30.0),  # 0.3
        waiting("inverse", 100),  # never measured: the median pace, 0.1, after dpn
    ]
    assert stage_eta(jobs, width=1) == pytest.approx(5 + 10)


def test_a_running_job_with_no_progress_yet_is_guessed_from_its_kind() -> None:
    jobs = [finished("dpn", 100, 10.0), running("dpn", 100, 0, 3.0)]
    assert stage_eta(jobs, width=2) == pytest.approx(10.0)


def test_nothing_measured_yet_is_unknown() -> None:
    jobs = [running("dpn", 3000, 0, 20.0), running("pixel", 3000, 0, 20.0), waiting("vae", 3000)]
    assert stage_eta(jobs, width=2) == math.inf
    assert _duration(stage_eta(jobs, width=2)) == "?"


def test_jobs_at_their_total_have_nothing_left() -> None:
    assert stage_eta([finished("dpn", 100, 50.0)], width=2) == 0.0
    # Done with its units but not yet exited; its pace is unknowable (no units measured) yet 0 s remain.
    assert stage_eta([JobState("x", 0.0, 0.0, 4.0)], width=1) == 0.0


def job(name: str, total: float, units: float | None, kind: str = "", started: float = 0.0) -> Job:
    progress = None if units is None else (lambda: units)
    made = Job(name, ["true"], Path("/dev/null"), total, progress, kind)
    made.started = started
    return made


def test_status_line_shows_each_running_job_and_the_slow_jobs_eta() -> None:
    pixel, dpn = job("train pixel", 3000, 3000), job("train dpn", 3000, 1250, started=10.0)
    pixel.returncode, pixel.seconds = 0, 2.0
    vae = job("train vae", 3000, 0)
    line = JobPool("train", 2, 30.0)._status([pixel], [dpn], [vae], now=100.0, elapsed=90.0)
    # vae takes pixel's free slot at the stage's median pace, (2/3000 + 90/1250) / 2 per unit: 109 s,
    # before dpn's 1750 * 90/1250 = 126 s are up.
    assert line == "[train] 1 done, 1 running (train dpn 1250/3000), 1 waiting; elapsed 1m30s, ETA 2m06s"


def test_status_line_names_a_job_that_reports_no_progress_and_does_not_guess_its_end() -> None:
    line = JobPool("collect", 2, 30.0)._status([], [job("collect reacher", 1500, None)], [], 60.0, 60.0)
    assert line == "[collect] 0 done, 1 running (collect reacher), 0 waiting; elapsed 1m00s, ETA ?"


def test_status_line_clamps_progress_past_the_total() -> None:
    over = job("dpn/task0/seed0", 100, 140, kind="dpn")  # a progress file a step past the end
    line = JobPool("sac", 2, 30.0)._status([], [over], [], now=60.0, elapsed=60.0)
    assert "(dpn/task0/seed0 100/100)" in line
    assert line.endswith("ETA 0m00s")


def test_kind_defaults_to_the_name() -> None:
    assert job("train dpn", 10, 0).kind == "train dpn"
    assert job("dpn/task0/seed0", 10, 0, kind="dpn").kind == "dpn"


def exiting(name: str, code: int, folder: Path) -> Job:
    return Job(name, [sys.executable, "-c", f"raise SystemExit({code})"], folder / f"{name}.log", 1.0, None)


def test_the_local_pool_runs_a_failing_job_once_and_the_others_still(tmp_path: Path) -> None:
    said: list[str] = []
    finished = JobPool("t", 2, 30.0, said.append).run(
        [exiting("bad", 3, tmp_path), exiting("ok", 0, tmp_path)]
    )
    assert {j.name: (j.returncode, j.attempts) for j in finished} == {"bad": (3, 1), "ok": (0, 1)}
    assert not any("retrying" in line for line in said)


def test_retries_run_a_failing_job_again_up_to_the_bound_calling_before_retry(tmp_path: Path) -> None:
    said: list[str] = []
    bad = exiting("bad", 3, tmp_path)
    calls: list[int] = []
    bad.before_retry = lambda: calls.append(bad.attempts)
    finished = JobPool("t", 1, 30.0, said.append, retries=2).run([bad])
    assert [(j.returncode, j.attempts) for j in finished] == [(3, 3)]
    assert calls == [1, 2]  # before the 2nd and 3rd attempts, not after the last
    assert [line.split(" (log")[0] for line in said if "start" in line] == [
        "[t] start bad", "[t] start bad (attempt 2 of 3)", "[t] start bad (attempt 3 of 3)",
    ]  # fmt: skip
    assert said[-1].startswith("[t] FAILED (exit 3; see") and said[-1].endswith("(1/1)")
