"""`dpn train` end to end: export, resume, bad input, and the regression test that DPN learns at all."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import sim.collect
from dpn.cli import main as dpn_main
from metric.checkpoint import list_versions, load_version, version_path
from metric.encoder import build_encoder
from trainer.run_state import STATE_JSON, STATE_TENSORS
from trainer.train import main, parse_config

FAST = [
    "--preset",
    "tiny",
    "--val-every",
    "10",
    "--log-every",
    "5",
    "--save-every",
    "10",
    "--val-segments",
    "32",
]


@pytest.fixture(scope="module")
def reacher(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data") / "reacher"
    assert sim.collect.main(["--env", "reacher", "--episodes", "40", "--size", "32", "--out", str(out)]) == 0
    return out


def run(data: Path, tmp: Path, *extra: str) -> list[str]:
    return [
        "--data",
        str(data),
        "--repo",
        str(tmp / "models"),
        "--name",
        "reach",
        "--out",
        str(tmp / "run"),
        *FAST,
        *extra,
    ]


def final_encoder(run_dir: Path, manifest_arch: dict) -> torch.nn.Module:
    """The trained encoder as it was in memory at the end, rebuilt from the training state."""
    from metric.encoder import EncoderConfig

    encoder = build_encoder(EncoderConfig.from_dict(manifest_arch))
    tensors = load_file(str(run_dir / STATE_TENSORS))
    encoder.load_state_dict(
        {k[len("model.encoder.") :]: v for k, v in tensors.items() if k.startswith("model.encoder.")}
    )
    return encoder.eval()


def test_train_exports_a_loadable_version(reacher: Path, tmp_path: Path) -> None:
    assert main(run(reacher, tmp_path, "--steps", "20")) == 0
    assert list_versions(tmp_path / "models", "reach") == [1]
    loaded = load_version(version_path(tmp_path / "models", "reach", 1))
    manifest = loaded.manifest
    assert manifest.method == "dpn" and manifest.steps_trained == 20
    assert manifest.dataset_fingerprint and manifest.huber_delta == 0.85
    assert manifest.training_config["preset"] == "tiny"
    assert "action_mse_d0_over_floor" in manifest.validation_metrics
    frames = torch.randint(0, 256, (6, 32, 32, 3), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(
            loaded.encoder(frames), final_encoder(tmp_path / "run", manifest.architecture)(frames)
        )
    with open(tmp_path / "run" / "val.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows] == [10, 20]
    assert {"action_mse_d0_over_floor", "kl", "plan_before", "plan_after"} <= set(rows[0])
    with open(tmp_path / "run" / "train.csv") as fh:
        assert "alpha_0" in next(csv.DictReader(fh))
    assert any((tmp_path / "run" / "tb").iterdir())
    # A second export is the next version, never an overwrite.
    assert main(run(reacher, tmp_path / "again", "--steps", "1", "--repo", str(tmp_path / "models"))) == 0
    assert list_versions(tmp_path / "models", "reach") == [1, 2]


def test_resume_continues_exactly(reacher: Path, tmp_path: Path) -> None:
    posterior = ["--plan-init", "posterior", "--seed", "3"]  # uses the torch RNG too
    assert main(run(reacher, tmp_path / "straight", "--steps", "20", *posterior)) == 0
    assert main(run(reacher, tmp_path / "split", "--steps", "10", *posterior)) == 0
    assert main(run(reacher, tmp_path / "split", "--steps", "20", "--resume", *posterior)) == 0
    assert json.loads((tmp_path / "split" / "run" / STATE_JSON).read_text())["step"] == 20
    assert load_version(version_path(tmp_path / "split" / "models", "reach", 2)).manifest.steps_trained == 20
    a = load_file(str(tmp_path / "straight" / "run" / STATE_TENSORS))
    b = load_file(str(tmp_path / "split" / "run" / STATE_TENSORS))
    for key in a:
        if key.startswith(("model.", "optim.")):
            assert torch.equal(a[key], b[key]), key
    with open(tmp_path / "split" / "run" / "val.csv") as fh:
        assert [int(r["step"]) for r in csv.DictReader(fh)] == [10, 20]


def test_resume_refuses_changed_options(
    reacher: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(run(reacher, tmp_path, "--steps", "2")) == 0
    capsys.readouterr()
    assert main(run(reacher, tmp_path, "--steps", "4", "--resume", "--lr", "0.1")) == 2
    assert "lr" in capsys.readouterr().err


def test_resume_into_a_schedule_that_starts_after_the_saved_step(
    reacher: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A finished run resumed as the first part of a curriculum equals the curriculum run straight."""
    schedule = ["--plan-points", "2", "--plan-points-from", "10", "--seed", "3"]
    assert main(run(reacher, tmp_path / "straight", "--steps", "20", *schedule)) == 0
    assert main(run(reacher, tmp_path / "split", "--steps", "10", "--seed", "3")) == 0
    assert main(run(reacher, tmp_path / "split", "--steps", "20", "--resume", *schedule)) == 0
    a = load_file(str(tmp_path / "straight" / "run" / STATE_TENSORS))
    b = load_file(str(tmp_path / "split" / "run" / STATE_TENSORS))
    for key in a:
        if key.startswith(("model.", "optim.")):
            assert torch.equal(a[key], b[key]), key
    # ... and the schedule took effect from step 10: the plain 20 steps end elsewhere.
    assert main(run(reacher, tmp_path / "plain", "--steps", "20", "--seed", "3")) == 0
    plain = load_file(str(tmp_path / "plain" / "run" / STATE_TENSORS))
    assert any(not torch.equal(plain[k], b[k]) for k in plain if k.startswith("model."))
    # A schedule that would have started before the saved step would rewrite the past: refused.
    assert main(run(reacher, tmp_path / "late", "--steps", "10", "--seed", "3")) == 0
    capsys.readouterr()
    late = ["--steps", "20", "--resume", "--plan-points", "2", "--plan-points-from", "5", "--seed", "3"]
    assert main(run(reacher, tmp_path / "late", *late)) == 2
    assert "plan_points" in capsys.readouterr().err


def test_plan_points_gate_starts_the_schedule_where_a_validation_passes_it(
    reacher: Path, tmp_path: Path
) -> None:
    """An always-open gate at validation 10 is plan_points from step 10; the open step survives --resume."""
    points = ["--plan-points", "2", "--seed", "3", "--save-every", "5"]
    assert main(run(reacher, tmp_path / "fixed", "--steps", "20", "--plan-points-from", "10", *points)) == 0
    gated = [*points, "--plan-points-gate", "100"]
    assert main(run(reacher, tmp_path / "gated", "--steps", "20", *gated)) == 0
    assert main(run(reacher, tmp_path / "split", "--steps", "15", *gated)) == 0
    assert json.loads((tmp_path / "split" / "run" / STATE_JSON).read_text())["schedule"] == {
        "plan_points_start": 10
    }
    assert main(run(reacher, tmp_path / "split", "--steps", "20", "--resume", *gated)) == 0
    fixed = load_file(str(tmp_path / "fixed" / "run" / STATE_TENSORS))
    for other in ("gated", "split"):
        state = load_file(str(tmp_path / other / "run" / STATE_TENSORS))
        assert all(torch.equal(fixed[k], state[k]) for k in fixed if k.startswith("model.")), other
    # A gate no validation passes leaves the plain run.
    assert main(run(reacher, tmp_path / "shut", "--steps", "20", *points, "--plan-points-gate", "1e-9")) == 0
    assert main(run(reacher, tmp_path / "plain", "--steps", "20", "--seed", "3", "--save-every", "5")) == 0
    shut, plain = (load_file(str(tmp_path / d / "run" / STATE_TENSORS)) for d in ("shut", "plain"))
    assert all(torch.equal(shut[k], plain[k]) for k in plain if k.startswith("model."))


def test_init_from_starts_from_another_runs_weights(reacher: Path, tmp_path: Path) -> None:
    """A curriculum step: H = 2 from an H = 1 run's weights, with a fresh optimiser and step count."""
    assert main(run(reacher, tmp_path / "first", "--steps", "10")) == 0
    first = load_file(str(tmp_path / "first" / "run" / STATE_TENSORS))
    # lr 1e-12: one Adam step moves each weight by ~1e-12, so the result shows where it started.
    argv = ["--init-from", str(tmp_path / "first" / "run"), "--horizon", "2", "--steps", "1", "--lr", "1e-12"]
    assert main(run(reacher, tmp_path / "second", *argv)) == 0
    second = load_file(str(tmp_path / "second" / "run" / STATE_TENSORS))
    assert json.loads((tmp_path / "second" / "run" / STATE_JSON).read_text())["step"] == 1
    models = [k for k in first if k.startswith("model.")]
    assert models and all(torch.allclose(first[k], second[k], atol=1e-9) for k in models)
    # A fresh run from the same seed starts elsewhere: the weights came from --init-from.
    assert main(run(reacher, tmp_path / "fresh", "--horizon", "2", "--steps", "1", "--lr", "1e-12")) == 0
    fresh = load_file(str(tmp_path / "fresh" / "run" / STATE_TENSORS))
    assert not all(torch.allclose(first[k], fresh[k], atol=1e-6) for k in models)


def test_init_from_refuses_another_architecture(
    reacher: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(run(reacher, tmp_path / "first", "--steps", "2")) == 0
    capsys.readouterr()
    narrow = ["--encoder.channels", "8", "8", "8", "8", "--steps", "2"]
    assert (
        main(run(reacher, tmp_path / "second", "--init-from", str(tmp_path / "first" / "run"), *narrow)) == 2
    )
    err = capsys.readouterr().err
    assert "--init-from" in err and "other shape" in err
    assert (
        main(run(reacher, tmp_path / "third", "--init-from", str(tmp_path / "nowhere"), "--steps", "2")) == 2
    )
    assert "--init-from" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--data", "/nonexistent/data"], "--data"),
        (["--method", "nope"], "--method"),
        (["--steps", "0"], "--steps"),
        (["--preset", "huge"], "--preset"),
        (["--huber-delta", "0"], "--huber-delta"),
        (["--val-fraction", "1.5"], "--val-fraction"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    reacher: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], field: str
) -> None:
    argv = ["--data", str(reacher), "--repo", str(tmp_path / "m"), "--out", str(tmp_path / "r"), *args]
    assert dpn_main(["train", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err and "Traceback" not in err
    assert not (tmp_path / "m").exists()


def test_resume_of_a_run_saved_before_an_option_existed(
    reacher: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A state.json without a later option (here split_seed) resumes if the option is at its default."""
    assert main(run(reacher, tmp_path, "--steps", "2")) == 0
    state = tmp_path / "run" / STATE_JSON
    meta = json.loads(state.read_text())
    del meta["config"]["split_seed"]
    state.write_text(json.dumps(meta))
    assert main(run(reacher, tmp_path, "--steps", "4", "--resume")) == 0
    assert json.loads(state.read_text())["step"] == 4
    capsys.readouterr()
    meta["step"] = 4
    state.write_text(json.dumps(meta))  # split_seed missing again
    assert main(run(reacher, tmp_path, "--steps", "6", "--resume", "--split-seed", "3")) == 2
    assert "split_seed" in capsys.readouterr().err


def test_resume_after_an_interruption_logs_each_step_once(reacher: Path, tmp_path: Path) -> None:
    assert main(run(reacher, tmp_path, "--steps", "10")) == 0
    # Rows logged after the last save, before a crash: the resumed run logs those steps again.
    for name in ("train.csv", "val.csv"):
        path = tmp_path / "run" / name
        columns = path.read_text().splitlines()[0].count(",")
        with open(path, "a") as fh:
            fh.write("15" + "," * columns + "\n")
    assert main(run(reacher, tmp_path, "--steps", "20", "--resume")) == 0
    for name, steps in (("train.csv", [5, 10, 15, 20]), ("val.csv", [10, 20])):
        with open(tmp_path / "run" / name) as fh:
            assert [int(float(r["step"])) for r in csv.DictReader(fh)] == steps, name


def test_resume_refuses_a_dataset_collected_again(
    reacher: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "data"
    shutil.copytree(reacher, data)
    assert main(run(data, tmp_path, "--steps", "4")) == 0
    argv = [
        "--env",
        "reacher",
        "--episodes",
        "40",
        "--size",
        "32",
        "--seed",
        "7",
        "--out",
        str(data),
        "--overwrite",
    ]
    assert sim.collect.main(argv) == 0
    capsys.readouterr()
    assert main(run(data, tmp_path, "--steps", "8", "--resume")) == 2
    assert "collected again" in capsys.readouterr().err


def test_resume_at_or_past_steps(reacher: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(run(reacher, tmp_path, "--steps", "4", "--val-every", "100")) == 0
    capsys.readouterr()
    assert main(run(reacher, tmp_path, "--steps", "2", "--resume", "--val-every", "100")) == 2
    assert "--steps" in capsys.readouterr().err
    # At --steps exactly nothing trains, but the version exported still carries its validation.
    assert main(run(reacher, tmp_path, "--steps", "4", "--resume", "--val-every", "100")) == 0
    manifest = load_version(version_path(tmp_path / "models", "reach", 2)).manifest
    assert manifest.steps_trained == 4 and "action_mse_d0_over_floor" in manifest.validation_metrics


def test_resume_without_state_is_a_usage_error(
    reacher: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(run(reacher, tmp_path, "--steps", "2", "--resume")) == 2
    assert "--resume" in capsys.readouterr().err


@pytest.mark.slow
def test_tiny_preset_learns_past_the_mean_action_floor(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Fails if DPN collapses to predicting the mean action again (seed 0, 1,500 steps).

    A collapsed run sits at ~1.0 of the floor in every action dim. At this budget the shoulder is
    learned and the elbow not yet: seeds 0-3 measured shoulder 0.07-0.10, elbow 0.82-0.91 of the
    floor (mean 0.46-0.51), so both bars below hold with a margin for every seed tried, not one.
    """
    torch.set_num_threads(1)
    data = tmp_path_factory.mktemp("learn") / "reacher"
    assert (
        sim.collect.main(["--env", "reacher", "--episodes", "500", "--size", "32", "--out", str(data)]) == 0
    )
    tmp = data.parent
    argv = [
        "--data",
        str(data),
        "--preset",
        "tiny",
        "--seed",
        "0",
        "--repo",
        str(tmp / "m"),
        "--out",
        str(tmp / "r"),
    ]
    assert main(argv) == 0
    metrics = load_version(version_path(tmp / "m", "dpn", 1)).manifest.validation_metrics
    ratios = np.array([metrics["action_mse_d0_over_floor"], metrics["action_mse_d1_over_floor"]])
    assert ratios.mean() < 0.8, ratios
    assert ratios.min() < 0.5, ratios


@pytest.mark.parametrize(
    ("argv", "steps", "grad_clip"),
    [
        (["--preset", "cpu"], 10000, 1.0),  # DPN's outer clip (docs/ablations/grad_clip.md)
        (["--method", "inverse"], 8000, 0.0),  # the baselines keep what they were measured with
        (["--method=vae", "--preset=cpu"], 8000, 0.0),
        (["--method", "pixel", "--preset", "cpu"], 8000, 0.0),
        (["--method", "vae", "--grad-clip", "2", "--steps", "5"], 5, 2.0),  # flags still win
        (["--preset", "tiny"], 1500, 0.0),
    ],
)
def test_preset_defaults_depend_on_the_method(argv: list[str], steps: int, grad_clip: float) -> None:
    config = parse_config(argv)
    assert (config.steps, config.grad_clip) == (steps, grad_clip)
