"""`dpn experiment` end to end at tiny scale: every stage, both transports, resume, numbers traced to runs.

Two invocations share one output folder. The first trains dpn and runs SAC over Zenoh on the paper's
reward, asked of the service with `--reward-transform paper` (dpn and the oracle); the second adds
pixel over HTTP on each model's served reward (-distance): the dataset and the dpn model are
reused, the oracle run is skipped (the transform does not touch its reward) and the dpn run is run
again (it does). Everything is real: `dpn collect`, `dpn train`,
`dpn serve` and SAC subprocesses.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dpn.experiment import main
from dpn.experiment_report import TABLE_COLUMN, eval_curve, normalise
from metric.checkpoint import list_versions

pytestmark = pytest.mark.timeout(240)

TINY = [
    "--env", "reacher", "--preset", "tiny", "--tasks", "0", "--seeds", "0", "--episodes", "12",
    "--size", "32", "--train-steps", "10", "--rl-steps", "150", "--learning-starts", "50",
    "--eval-every", "50", "--eval-episodes", "1", "--jobs", "2", "--progress-every-s", "5",
]  # fmt: skip
EPISODE_STEPS = 50  # dpn/Reacher-v0's time limit


def first_table(markdown: str) -> list[list[str]]:
    """The body rows of the first Markdown table, as lists of stripped cells."""
    lines = markdown.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    body = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        body.append([cell.strip() for cell in line.strip("|").split("|")])
    return body


def returns(folder: Path) -> list[float]:
    with open(folder / "train.csv", newline="") as fh:
        return [float(row["return"]) for row in csv.DictReader(fh)]


class Outcome:
    def __init__(self, out: Path, codes: list[int], marks: dict[Path, int], first_dpn: dict[str, Any]):
        self.out, self.codes, self.marks_after_first = out, codes, marks
        self.first_dpn = first_dpn  # the first invocation's dpn run (the second replaces it)
        self.results: dict[str, Any] = json.loads((out / "results.json").read_text())


@pytest.fixture(scope="module")
def outcome(tmp_path_factory: pytest.TempPathFactory) -> Outcome:
    out = tmp_path_factory.mktemp("experiment") / "exp"
    first = main([
        *TINY, "--methods", "dpn", "--transport", "zenoh", "--reward-transform", "paper", "--out", str(out),
    ])  # fmt: skip
    marks = {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("done.json")}
    dpn_run = out / "runs" / "dpn" / "task0" / "seed0"
    first_dpn = {"done": json.loads((dpn_run / "done.json").read_text()), "returns": returns(dpn_run)}
    second = main([*TINY, "--methods", "dpn,pixel", "--transport", "http", "--out", str(out)])
    return Outcome(out, [first, second], marks, first_dpn)


def test_every_stage_wrote_its_outputs(outcome: Outcome) -> None:
    out = outcome.out
    assert outcome.codes == [0, 0]
    assert json.loads((out / "data" / "reacher" / "dataset.json").read_text())["episodes"] == 12
    for method in ("dpn", "pixel"):
        assert (out / "models" / method / "1" / "encoder.safetensors").is_file()
    for png in ("distance_vs_steps.png", "metric_along_trajectory.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (out / "results.md").read_text()
    assert f"| method | {TABLE_COLUMN} |" in table
    assert [row[0] for row in first_table(table)] == ["dpn", "pixel", "oracle"]
    assert set(outcome.results["methods"]) == {"dpn", "pixel", "oracle"}
    assert outcome.results["sac"]["train_freq"] == 1 and outcome.results["sac"]["gradient_steps"] == 1
    # No transform asked: each model's served one, which its manifest names (-distance by default).
    assert outcome.results["reward_transform"] is outcome.results["sac"]["reward_transform"] is None
    assert "each model's reward as served, by its manifest's `reward_transform` (-Huber distance" in table


def test_resume_reuses_data_and_models_and_skips_finished_runs(outcome: Outcome) -> None:
    out = outcome.out
    assert list_versions(out / "models", "dpn") == [1]  # reused, not retrained
    assert len(outcome.marks_after_first) == 2  # dpn and oracle
    for marker, mtime in outcome.marks_after_first.items():
        rerun = marker.stat().st_mtime_ns != mtime
        # The served transform instead of the one asked for changes dpn's rewards (run again), not
        # the oracle's (skipped).
        assert rerun == (marker.parts[-4] == "dpn"), f"{marker}: run again {rerun}"
    second = json.loads((out / "timings.json").read_text())[-1]["stages"]
    assert second["collect"]["reused"] is True
    assert second["train"]["reused"] == ["dpn"] and second["train"]["trained"] == ["train pixel"]
    assert second["sac"]["ran"] == 2


def test_rewards_came_over_each_transport_with_each_transform(outcome: Outcome) -> None:
    runs = {r["method"]: r for r in outcome.results["runs"]}
    assert {m: r["transport"] for m, r in runs.items()} == {"dpn": "http", "pixel": "http", "oracle": "env"}
    assert {m: r["reward_transform"] for m, r in runs.items()} == {
        "dpn": "neg-distance", "pixel": "neg-distance", "oracle": None,
    }  # fmt: skip
    first = outcome.first_dpn
    assert first["done"]["spec"]["transport"] == "zenoh"
    assert first["done"]["spec"]["reward_transform"] == first["done"]["result"]["reward_transform"] == "paper"
    assert first["done"]["spec"]["served_transform"] == "neg-distance"  # asked for paper all the same
    # The paper's reward, -exp(distance), is at most -1 at every step.
    assert len(first["returns"]) == 150 // EPISODE_STEPS
    assert all(r <= -EPISODE_STEPS for r in first["returns"])
    for method in ("dpn", "pixel", "oracle"):
        got = returns(outcome.out / "runs" / method / "task0" / "seed0")
        assert len(got) == 150 // EPISODE_STEPS
        assert all(r <= 0 for r in got)  # -distance: the env's (oracle) or the metric's
    # Pixel distances are ~0.005: -distance sums to well above -1 per step, which -exp never is.
    pixel = returns(outcome.out / "runs" / "pixel" / "task0" / "seed0")
    assert all(r > -EPISODE_STEPS for r in pixel)


def test_every_number_traces_to_a_run(outcome: Outcome) -> None:
    out, results = outcome.out, outcome.results
    table = (out / "results.md").read_text()
    for record in results["runs"]:
        steps, distances = eval_curve(out / record["eval_csv"])
        done = json.loads((out / record["done_json"]).read_text())
        assert record["curve"] == {"env_steps": steps, "true_distance": distances}
        assert steps == [50, 100, 150]
        assert record["final_true_distance"] == distances[-1] == done["result"]["final_goal_distance"]
        assert done["spec"]["steps"] == record["steps"] == 150
    for method, summary in results["methods"].items():
        finals = [r["final_true_distance"] for r in results["runs"] if r["method"] == method]
        assert summary["runs"] == len(finals) == 1
        assert math.isclose(summary["final_true_distance_mean"], float(np.mean(finals)))
        assert summary["final_true_distance_sem"] is None  # one run: no standard error
        assert f"| {method} | {summary['final_true_distance_mean']:.4f} ± n/a | 1 |" in table
        curves = [r["curve"]["true_distance"] for r in results["runs"] if r["method"] == method]
        assert np.allclose(summary["curve"]["mean"], np.mean(curves, axis=0))
        plotted = results["metric_along_trajectory"][method]
        measured = [json.loads((out / f).read_text()) for f in plotted["rollouts"]]
        assert set(plotted["normalised_mean"]) == {"true distance", "dpn", "pixel"}
        assert np.allclose(
            plotted["normalised_mean"]["true distance"], normalise(np.array(measured[0]["true_distance"]))
        )
        assert np.allclose(
            plotted["normalised_mean"]["dpn"], normalise(np.array(measured[0]["distances"]["dpn"]))
        )
        assert len(measured[0]["true_distance"]) == EPISODE_STEPS + 1


def test_bad_input_names_the_option(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--methods", "dpn,frobnicate", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--methods" in err and "frobnicate" in err and "Traceback" not in err
    assert main(["--tasks", "0,x", "--out", str(tmp_path)]) == 2
    assert "--tasks" in capsys.readouterr().err
    # dpn rl's rule for --gradient-steps, checked before anything is collected or trained.
    assert main(["--gradient-steps", "0", "--out", str(tmp_path)]) == 2
    assert "--gradient-steps" in capsys.readouterr().err
    from dpn.experiment_plan import ExperimentConfig, make_plan

    assert make_plan(ExperimentConfig(gradient_steps=-1)).methods


def test_demo_is_a_small_cpu_experiment_of_dpn_against_pixel() -> None:
    from dpn.demo import DemoConfig, demo_experiment
    from dpn.experiment_plan import ExperimentConfig, make_plan

    assert ExperimentConfig().reward_transform is None  # `dpn experiment`: each model's served reward
    cfg = demo_experiment(DemoConfig())
    plan = make_plan(cfg)
    assert cfg.preset == "cpu" and cfg.env == "reacher" and cfg.oracle
    assert cfg.reward_transform is None  # the demo too: -distance, as its models serve it
    assert {"dpn", "pixel"} <= set(plan.methods) and plan.rows[-1] == "oracle"
    assert len(plan.tasks) * len(plan.seeds) * len(plan.rows) <= 6  # sized for 2 cores in < 20 min


@pytest.mark.parametrize("moved", [[0.01, 0.03], [None, None]])
def test_table_has_a_distractor_column_only_where_runs_report_one(moved: list[float | None]) -> None:
    from dpn.experiment_plan import ExperimentConfig, make_plan
    from dpn.experiment_report import DISTRACTOR_COLUMN, markdown, method_summary

    cfg = ExperimentConfig(env="pusher", methods="dpn", oracle=False, tasks="0", seeds="0,1")
    curve = {"env_steps": [1000], "true_distance": [0.1]}
    records = [
        {"method": "dpn", "final_true_distance": d, "final_distractor_displacement": m, "curve": curve,
         "transport": "zenoh"}
        for d, m in zip([0.10, 0.20], moved, strict=True)
    ]  # fmt: skip
    summary = method_summary(["dpn"], records)
    dataset = {"episodes": 1, "length": 1, "image_size": 48, "seed": 0, "fingerprint": "f"}
    # The floor column reads the planner's per-dim ratios, not the summed (multi-step) ones.
    val = {"action_mse_d0_over_floor": 0.031, "action_mse_d1_over_floor": 0.904}
    val |= {"summed_action_mse_d0_over_floor": 0.5, "action_mse_noplan_d0_over_floor": 1.0}
    models = {"dpn": {"version": 1, "steps_trained": 5, "validation_metrics": val}}
    table = markdown(cfg, make_plan(cfg), models, summary, {}, dataset, records)
    header = next(line for line in table.splitlines() if line.startswith("| method"))
    if moved[0] is None:
        assert (
            DISTRACTOR_COLUMN not in header and summary["dpn"]["final_distractor_displacement_mean"] is None
        )
    else:
        assert DISTRACTOR_COLUMN in header
        assert "| dpn | 0.1500 ± 0.0500 | 0.0200 ± 0.0100 | 2 | 1 | 5 | 0.03, 0.90 |" in table


def test_floor_column_is_a_dash_for_models_without_action_metrics() -> None:
    from dpn.experiment_report import floor_cell

    assert floor_cell(None) == "-"  # the oracle row: no model
    assert floor_cell({"validation_metrics": {"recon_mse": 0.01}}) == "-"  # a VAE
    assert floor_cell({"validation_metrics": {"action_mse_d0_over_floor": 0.5}}) == "0.50"


def _processes_mentioning(text: str) -> list[int]:
    """PIDs whose command line contains `text` (from /proc; Linux)."""
    pids = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if text in cmdline.read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                pids.append(int(cmdline.parent.name))
        except OSError:  # the process ended while we looked
            continue
    return pids


def test_sigterm_stops_the_runs_and_the_service_and_leaves_no_orphans(tmp_path: Path) -> None:
    """`kill` mid-experiment behaves like Ctrl-C: exit 130, every subprocess it started gone."""
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    argv = [*TINY, "--methods", "dpn", "--rl-steps", "5000", "--out", str(out)]
    process = subprocess.Popen([sys.executable, "-m", "dpn", "experiment", *argv], stderr=subprocess.PIPE)
    deadline = time.monotonic() + 180
    while not list(out.glob("runs/*/task0/seed0/progress.txt")):  # SAC runs are going
        assert process.poll() is None and time.monotonic() < deadline, "no SAC run started"
        time.sleep(0.5)
    children = [pid for pid in _processes_mentioning(str(out)) if pid != process.pid]
    assert children, "expected the service and SAC runs as subprocesses"
    process.terminate()
    assert process.wait(timeout=60) == 130
    assert b"interrupted" in (process.stderr.read() if process.stderr else b"")
    time.sleep(1)
    assert _processes_mentioning(str(out)) == []


def test_a_model_trained_before_a_config_field_existed_is_reused() -> None:
    from dpn.experiment_train import LOCATION_FIELDS, same_training
    from trainer.config import TrainConfig, config_dict, preset_config

    absent = config_dict(TrainConfig())
    expected = config_dict(preset_config("cpu"))
    recorded = {k: v for k, v in expected.items() if k != "point_noise"}  # as if it did not exist yet
    assert expected["point_noise"] == absent["point_noise"]
    assert same_training(recorded, expected, absent, LOCATION_FIELDS)
    # A recorded field that differs, or a new field set away from its default, is another training.
    assert not same_training({**expected, "steps": -1}, expected, absent, LOCATION_FIELDS)
    changed = {**expected, "beta": absent["beta"] + 1}
    assert not same_training({k: v for k, v in expected.items() if k != "beta"}, changed, absent, set())
