"""`dpn train`'s configuration: presets, the JSON job file and what a run records (no training here)."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pytest

from trainer.config import (
    METHOD_NAMES,
    PRESET_NAMES,
    TrainConfig,
    UsageError,
    config_dict,
    config_from_dict,
    preset_config,
    read_config,
    write_config,
)
from trainer.train import parse_config, resolve_for_dataset

FIXTURES = Path(__file__).parent / "fixtures" / "trainer"
# What `dpn experiment` ignores when it compares a recorded training config with the one it expects.
LOCATION_FIELDS = {
    "repo",
    "out",
    "name",
    "data",
    "threads",
    "device",
    "resume",
    "world_size",
    "fail_fast_fraction",
}
# Options added after the fixtures were recorded, with what a record without them means (their
# TrainConfig default: the behaviour before they existed).
ADDED_SINCE_FIXTURES = {"fail_fast_fraction": 0.0, "temporal_weight": 0.0}
# Values changed on purpose since: 0 lets the dataset decide, which gives every 2-D env of the
# fixtures the 2 it had (test_resolve_for_dataset_fills_what_the_dataset_decides).
CHANGED_SINCE_FIXTURES = {"latent_action_dim": 0}


def test_the_recorded_training_config_is_predicted_exactly() -> None:
    # `dpn experiment` reuses a model when its manifest's training_config equals what it expects
    # (trainer.config + resolve_for_dataset): the dict must stay the same for the same settings.
    fixture = json.loads((FIXTURES / "pusher_manifests.json").read_text())
    for method, recorded in fixture["training_config"].items():
        config = dataclasses.replace(
            preset_config("cpu", method), data=Path("data/pusher48"), steps=3000, threads=1
        )
        expected = config_dict(resolve_for_dataset(config, fixture["dataset"]))
        assert set(expected) == set(recorded) - {"world_size"} | set(ADDED_SINCE_FIXTURES), method
        added = {k for k in ADDED_SINCE_FIXTURES if k not in recorded}
        assert all(expected[k] == ADDED_SINCE_FIXTURES[k] for k in added - {"fail_fast_fraction"}), method
        assert {k: v for k, v in expected.items() if k not in LOCATION_FIELDS | added} == {
            k: v for k, v in recorded.items() if k not in LOCATION_FIELDS
        }, method


def test_presets_are_the_values_they_were() -> None:
    before = json.loads((FIXTURES / "presets.json").read_text())
    assert set(PRESET_NAMES) - set(before) == {"manipulation"}  # a file of its own, `base = "cpu"`
    for preset in (p for p in PRESET_NAMES if p != "manipulation"):
        base = before[preset]["dpn"]
        for method in METHOD_NAMES:
            # Then preset_config left `method` at dpn; now it names the method it is for.
            expected = {**base, **(before[preset][method] if method != "dpn" else {}), "method": method}
            expected.update(CHANGED_SINCE_FIXTURES)
            now = config_dict(preset_config(preset, method))
            assert {k: v for k, v in now.items() if k not in ADDED_SINCE_FIXTURES} == expected, (
                preset,
                method,
            )
    for method in METHOD_NAMES:  # manipulation is cpu but for what its file names
        cpu, now = (
            config_dict(preset_config("cpu", method)),
            config_dict(preset_config("manipulation", method)),
        )
        changed = {k for k in now if now[k] != cpu[k]}
        manipulation = {"preset", "steps", "point_motion_power", "temporal_weight", "temporal_future_goals"}
        assert changed <= manipulation, (method, changed)
        assert now["steps"] == 3000 and (method != "dpn" or now["temporal_weight"] > 0), method
    # A preset may turn an added option on (fail-fast: a run that learns never trips it, cpu.toml).
    assert preset_config("cpu").fail_fast_fraction == 0.3 and preset_config("tiny").fail_fast_fraction == 0.0


def test_resolve_for_dataset_fills_what_the_dataset_decides() -> None:
    config = resolve_for_dataset(preset_config("cpu"), {"image_size": 32, "state_dim": 4, "action_dim": 7})
    assert (config.encoder.image_size, config.state_dim, config.latent_action_dim) == (32, 4, 7)
    imported = {"image_size": 32, "arrays": {"actions": {"shape": [9, 3]}, "states": {"shape": [10, 4]}}}
    assert resolve_for_dataset(preset_config("cpu"), imported).latent_action_dim == 3
    fixed = dataclasses.replace(preset_config("cpu"), latent_action_dim=2)
    assert (
        resolve_for_dataset(fixed, {"image_size": 32, "state_dim": 4, "action_dim": 7}).latent_action_dim == 2
    )
    no_state = dataclasses.replace(preset_config("cpu"), join_state=False)
    assert resolve_for_dataset(no_state, {"image_size": 32, "state_dim": 4}).state_dim == 0
    with pytest.raises(UsageError, match="--join-state"):
        resolve_for_dataset(preset_config("cpu"), {"image_size": 32, "state_dim": 0})


def test_config_dict_round_trips() -> None:
    for preset in PRESET_NAMES:
        for method in METHOD_NAMES:
            config = dataclasses.replace(preset_config(preset, method), data=Path("d"))
            assert config_from_dict(config_dict(config)) == config
    partial = config_from_dict({"method": "vae", "preset": "tiny", "encoder": {"channels": [8, 8, 8, 8]}})
    assert partial == dataclasses.replace(
        preset_config("tiny", "vae"),
        encoder=dataclasses.replace(preset_config("tiny").encoder, channels=(8, 8, 8, 8)),
    )


@pytest.mark.parametrize(
    ("data", "named"),
    [({"beta": 1, "bogus": 2}, "bogus"), ({"plan_init": "random"}, "plan_init"), ({"method": "x"}, "method")],
)
def test_config_from_dict_refuses_what_is_no_option(data: dict[str, object], named: str) -> None:
    with pytest.raises(UsageError, match=named):
        config_from_dict(data)


def test_config_file_round_trips_and_flags_override_it(tmp_path: Path) -> None:
    config = parse_config(["--data", "d", "--method", "inverse", "--preset", "tiny", "--steps", "7"])
    write_config(tmp_path / "job.json", config)
    assert read_config(tmp_path / "job.json") == config
    assert parse_config(["--config", str(tmp_path / "job.json")]) == config
    again = parse_config(["--config", str(tmp_path / "job.json"), "--seed", "3", "--lr", "0.01"])
    assert again == dataclasses.replace(config, seed=3, lr=0.01)
    with pytest.raises(UsageError, match="--config"):
        read_config(tmp_path / "missing.json")
    for beside, flag in ((["--preset", "cpu"], "--preset"), (["--method", "nope"], "--method")):
        with pytest.raises(UsageError, match=flag):
            parse_config(["--config", str(tmp_path / "job.json"), *beside])
    with pytest.raises(UsageError, match="--vae-beta"):  # the file's method is inverse
        parse_config(["--config", str(tmp_path / "job.json"), "--vae-beta", "2"])


def test_every_method_name_has_a_factory() -> None:
    from trainer.methods import METHODS

    assert tuple(METHODS) == METHOD_NAMES


def test_train_config_defaults_are_a_valid_record_and_what_they_were() -> None:
    assert config_from_dict(config_dict(TrainConfig())) == TrainConfig()
    before = json.loads((FIXTURES / "defaults.json").read_text())["defaults"]
    assert config_dict(TrainConfig()) == {**before, **ADDED_SINCE_FIXTURES, **CHANGED_SINCE_FIXTURES}


def test_every_preset_file_sets_every_option_it_decides() -> None:
    # A preset is the whole file: nothing it decides hides in TrainConfig's defaults.
    from trainer.config import PRESET_DIR, RunOptions, option_names, preset_file

    decided = set(config_dict(TrainConfig())) - option_names(RunOptions) - {"state_dim", "encoder"} | {
        "steps"
    }
    encoder = set(TrainConfig().encoder.to_dict()) - {"image_size", "point_weights"}
    assert sorted(p.stem for p in PRESET_DIR.glob("*.toml")) == sorted(PRESET_NAMES)
    for preset in PRESET_NAMES:
        values = dict(preset_file(preset))
        assert set(values.pop("method", {})) <= set(METHOD_NAMES) - {"dpn"}, preset
        assert set(values.pop("encoder")) == encoder, preset
        assert set(values) == decided, (preset, decided ^ set(values))


def help_text(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    with pytest.raises(SystemExit) as exit_:
        parse_config([*argv, "--help"])
    assert exit_.value.code == 0
    return capsys.readouterr().out


def test_help_shows_the_choices_and_the_methods_own_group(capsys: pytest.CaptureFixture[str]) -> None:
    text = help_text(capsys)
    assert "{dpn,inverse,vae,pixel,temporal}" in text and "{paper,cpu,manipulation,tiny}" in text
    for group in ("encoder options", "validation options", "dpn options"):
        assert group in text
    assert "--beta" in text and "--n-plan-steps" in text and "--vae-beta" not in text
    assert "temporal options" in text and "--temporal-expectile" in text  # the step-count term's
    vae = help_text(capsys, "--method", "vae")
    assert "vae options" in vae and "--vae-beta" in vae
    assert "dpn options" not in vae and "--beta " not in vae and "--temporal-expectile" not in vae
    temporal = help_text(capsys, "--method=temporal")
    assert "--temporal-expectile" in temporal and re.search(r"\(default:\s+4000\)", temporal)  # its steps
    # What the trainer fills in is no flag at all.
    for text in (help_text(capsys), vae):
        assert "--state-dim" not in text and "--encoder.image-size" not in text
        assert "--encoder.point-weights" not in text


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["--method", "vae", "--beta", "1"], "--beta"),
        (["--method", "vae", "--no-learn-alpha"], "--no-learn-alpha"),
        (["--method", "pixel", "--temporal-expectile=0.5"], "--temporal-expectile"),
        (["--vae-beta", "2"], "--vae-beta"),  # the default method is dpn
        (["--method", "temporal", "--hidden", "64"], "--hidden"),
        (["--state-dim", "4"], "--state-dim"),
        (["--encoder.image-size", "32"], "--encoder.image-size"),
        (["--method", "inverse", "--encoder.no-point-weights"], "--encoder.point-weights"),
    ],
)
def test_a_flag_the_method_does_not_take_is_one_line_and_exit_2(
    argv: list[str], flag: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from trainer.train import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"dpn train: error: {flag}:"), err
    assert "Traceback" not in err


def test_method_options_keep_their_names_and_shared_ones_apply_to_both() -> None:
    config = parse_config(["--method", "inverse", "--hidden", "64", "--point-motion-power", "2"])
    assert (config.method, config.hidden, config.point_motion_power) == ("inverse", 64, 2.0)
    config = parse_config(
        ["--n-plan-steps", "3", "--encoder.channels", "8", "8", "8", "8", "--val-every", "7"]
    )
    assert (config.n_plan_steps, config.encoder.channels, config.val_every) == (3, (8, 8, 8, 8), 7)
    # The other methods' options keep the preset's values: every run records every field.
    assert config_dict(parse_config(["--method", "vae"])) == config_dict(preset_config("cpu", "vae"))
    # DPN's step-count term is the temporal method's loss: its options are DPN's flags too.
    config = parse_config(["--preset", "manipulation", "--temporal-future-goals", "0.25"])
    assert (config.method, config.temporal_weight, config.temporal_future_goals) == ("dpn", 10.0, 0.25)
