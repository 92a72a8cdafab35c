"""The typed hand-offs of `dpn experiment`: SAC options declared once, the SAC run spec, the training job.

A spec.json is what a finished run is recognised by, `dpn demo` runs an ExperimentConfig (and prints
its command line), and `dpn experiment` runs each `dpn train` job from a job.json: each would break
silently across a process boundary, so each is pinned here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import io
import json
import re
import shlex
import sys
from pathlib import Path
from typing import Any

import pytest
import tyro

# The spec in runs/pusher/runs/dpn/task0/seed0/done.json (docs/results.md's pusher rows): a run is
# recognised as done by comparing specs, so the experiment must keep writing exactly this.
PUSHER_SPEC = {
    "reward_transform": None, "served_transform": "neg-distance", "env": "pusher", "task": 0, "seed": 0,
    "method": "dpn", "model": "dpn", "version": 1,
    "weights_sha256": "c38372a6f50b48d69ebb40c01533e128097cd4186b443a06dd5e96907eddaa8c",
    "reward": "zenoh", "zenoh_connect": ["tcp/127.0.0.1:39129"], "transport": "zenoh", "steps": 10000,
    "learning_starts": 1000, "train_freq": 1, "gradient_steps": 1, "eval_every": 1000, "eval_episodes": 4,
    "image_size": 48,
}  # fmt: skip
SAC_FLAGS = {"--learning-starts", "--train-freq", "--gradient-steps", "--eval-every", "--eval-episodes"}


def test_the_sac_run_spec_is_the_one_finished_runs_recorded(tmp_path: Path) -> None:
    from dpn.experiment import Experiment
    from dpn.experiment_defaults import parse_experiment
    from dpn.experiment_plan import DONE, Run, write_json
    from dpn.experiment_service import LoopbackService
    from dpn.sac_run_spec import SacRunSpec

    argv = [
        "--env",
        "pusher",
        "--methods",
        "dpn",
        "--no-oracle",
        "--data",
        str(tmp_path),
        "--out",
        str(tmp_path),
    ]
    experiment = Experiment(parse_experiment(argv))
    model = {"name": "dpn", "version": 1, "weights_sha256": PUSHER_SPEC["weights_sha256"], "image_size": 48}
    models = {"dpn": model | {"reward_transform": "neg-distance"}}
    service = LoopbackService("http://127.0.0.1:1", "tcp/127.0.0.1:39129")
    spec = experiment.run_spec(Run("dpn", 0, 0), models, service, 48)
    assert list(spec.to_dict().items()) == list(PUSHER_SPEC.items())  # keys, their order and values
    oracle = experiment.run_spec(Run("oracle", 0, 0), models, service, 48)
    assert set(PUSHER_SPEC) - set(oracle.to_dict()) == {"reward_transform", "served_transform"}
    for one in (spec, oracle):  # JSON and back, through the file the subprocess reads
        assert SacRunSpec.from_dict(json.loads(json.dumps(one.to_dict()))) == one
        one.write(tmp_path / one.method)
        assert SacRunSpec.read(tmp_path / one.method) == one
    # Done: the same spec, whichever transport brought its rewards; not: another spec.
    other_transport = {"transport": "http", "reward": "http://127.0.0.1:2", "zenoh_connect": []}
    write_json(tmp_path / "done" / DONE, {"spec": PUSHER_SPEC | other_transport, "result": {}})
    assert spec.is_done(tmp_path / "done") and not oracle.is_done(tmp_path / "done")
    assert not dataclasses.replace(spec, steps=9999).is_done(tmp_path / "done")


def test_a_misspelt_spec_key_is_named_before_sac_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dpn import experiment_run
    from dpn.experiment_plan import SPEC, write_json

    record = dict(PUSHER_SPEC)
    record["lerning_starts"] = record.pop("learning_starts")
    write_json(tmp_path / SPEC, record)
    assert experiment_run.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'lerning_starts'" in err and "missing key 'learning_starts'" in err
    assert "Traceback" not in err and not (tmp_path / "train.csv").exists()


@pytest.mark.parametrize(
    "changes",
    [{}, {"reward_transform": "paper", "transport": "http", "learning_starts": 7, "out": Path("a b")}],
)
def test_the_demo_prints_the_experiment_it_runs(changes: dict[str, Any]) -> None:
    from dpn.demo import DemoConfig, demo_experiment
    from dpn.experiment_defaults import command_line, parse_experiment

    cfg = demo_experiment(dataclasses.replace(DemoConfig(), **changes))
    line = command_line(cfg)
    assert line.startswith("dpn experiment --env reacher ")
    assert parse_experiment(shlex.split(line)[2:]) == cfg
    pusher = parse_experiment(["--env=pusher", "--no-oracle", "--reward-transform", "paper", "--data", "d"])
    assert parse_experiment(shlex.split(command_line(pusher))[2:]) == pusher


def cli_flags(cls: Any, **kwargs: Any) -> set[str]:
    """The flags a tyro CLI's --help lists."""
    text = io.StringIO()
    with contextlib.redirect_stdout(text), pytest.raises(SystemExit):
        tyro.cli(cls, args=["--help"], **kwargs)
    return set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", text.getvalue())) - {"--help"}


def test_the_clis_keep_their_flags_and_sac_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    """The SAC options are declared once (SacOptions), yet every CLI keeps its flags and defaults."""
    from clients.sac import Config
    from clients.sac_options import SacOptions
    from dpn.demo import DemoConfig
    from dpn.experiment_defaults import defaults_for, parse_experiment
    from dpn.experiment_plan import ExperimentConfig

    monkeypatch.setenv("COLUMNS", "200")
    loader = importlib.util.spec_from_file_location("bench_rl", Path(__file__).parents[1] / "bench" / "rl.py")
    assert loader is not None and loader.loader is not None
    bench = importlib.util.module_from_spec(loader)
    monkeypatch.setitem(sys.modules, "bench_rl", bench)
    loader.loader.exec_module(bench)
    rl = "--buffer-size --camera --control --env --env-kwargs --follow-active --goal-distance --goal-image --import"
    rl += " --joint-speed --model"
    rl += " --n-envs --n-workers --namespace --no-follow-active --out --retry-s --reward --reward-transform --seed"
    rl += " --steps --task --torch-threads --version --views --worker-keys --workers --zenoh-connect"
    rl += " --zenoh-mode --zenoh-tls-ca --zenoh-tls-cert --zenoh-tls-key"
    experiment = (
        "--data --data-seed --env --episodes --jobs --length --methods --no-oracle --oracle --out --preset"
    )
    experiment += (
        " --progress-every-s --reward-transform --rl-steps --seeds --size --tasks --train-seed --train-steps"
    )
    experiment += " --backend --ray-address --retries --train-gpus --zenoh-router"  # the Ray backend's
    demo = (
        "--episodes --jobs --methods --out --reward-transform --rl-steps --seeds --size --tasks --train-steps"
    )
    bench_flags = "--env --image-size --n-envs --out --repeats --runtime --seed --steps --task --threads --learning-starts"
    assert cli_flags(Config) == set(rl.split()) | SAC_FLAGS
    assert cli_flags(ExperimentConfig) == {*experiment.split(), "--transport"} | SAC_FLAGS
    assert cli_flags(ExperimentConfig, default=defaults_for("pusher")) == cli_flags(ExperimentConfig)
    assert cli_flags(DemoConfig) == {*demo.split(), "--transport"} | SAC_FLAGS  # + 4 SAC flags
    assert cli_flags(bench.Config) == set(bench_flags.split()) | {"--train-freq", "--gradient-steps"}

    def sac_of(cfg: Any) -> dict[str, int]:
        return dataclasses.asdict(SacOptions.of(cfg))

    sb3 = {
        "learning_starts": 100,
        "train_freq": 1,
        "gradient_steps": 1,
        "eval_every": 1000,
        "eval_episodes": 4,
    }
    assert sac_of(tyro.cli(Config, args=[])) == sac_of(parse_experiment([])) == sb3
    assert sac_of(tyro.cli(DemoConfig, args=[])) == sb3
    assert sac_of(parse_experiment(["--env", "pusher"])) == sb3 | {"learning_starts": 1000}
    assert parse_experiment(["--env", "rope", "--train-freq", "4"]).train_freq == 4
    assert tyro.cli(Config, args=["--learning-starts", "7"]).learning_starts == 7
    bench_cfg = tyro.cli(bench.Config, args=[])
    assert (bench_cfg.learning_starts, bench_cfg.train_freq, bench_cfg.gradient_steps) == (800, 1, 1)


def test_a_training_job_is_the_preset_in_the_experiments_folders(tmp_path: Path) -> None:
    """The job.json `dpn train --config` runs, and the record that predicts its manifest's."""
    from dpn.experiment_defaults import parse_experiment
    from dpn.experiment_train import expected_training, training_job
    from trainer.config import config_dict, preset_config, read_config, write_config

    cfg = parse_experiment(["--preset", "tiny", "--train-steps", "10", "--train-seed", "3"])
    job = training_job(cfg, "vae", tmp_path / "data", tmp_path / "models", tmp_path / "train" / "vae")
    write_config(tmp_path / "job.json", job)
    assert read_config(tmp_path / "job.json") == job
    expected = expected_training(job, {"image_size": 32})
    preset = config_dict(preset_config("tiny", "vae"))
    changed = {k for k in preset if preset[k] != expected[k]} - {"method"}  # the preset's may be vae's
    assert changed == {"data", "repo", "name", "out", "seed", "threads", "steps", "encoder"}
    assert (expected["method"], expected["steps"], expected["seed"], expected["threads"]) == ("vae", 10, 3, 1)
    assert expected["encoder"]["image_size"] == 32


def test_an_interrupted_training_of_the_same_job_resumes(tmp_path: Path) -> None:
    from dpn.experiment_defaults import parse_experiment
    from dpn.experiment_plan import write_json
    from dpn.experiment_train import expected_training, resumable, training_job
    from trainer.run_state import STATE_JSON

    cfg = parse_experiment(["--preset", "tiny", "--train-steps", "10"])
    job = training_job(cfg, "dpn", tmp_path / "data", tmp_path / "models", tmp_path / "train")
    expected = expected_training(job, {"image_size": 32, "state_dim": 4})
    assert not resumable(job, expected, "f")  # nothing to resume

    def state(config: dict[str, Any], step: int) -> None:
        write_json(
            tmp_path / "train" / STATE_JSON, {"config": config, "step": step, "dataset_fingerprint": "f"}
        )

    state(expected | {"steps": 20}, 5)  # a longer budget: resumable
    assert resumable(job, expected, "f") and not resumable(job, expected, "another dataset")
    state(expected, 11)  # past this job's steps
    assert not resumable(job, expected, "f")
    state(expected | {"batch_size": expected["batch_size"] + 1}, 5)  # another training
    assert not resumable(job, expected, "f")
