"""Motion-weighted feature points: fitted on training episodes at export, carried by the weights file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

import sim.collect
from dpn.cli import main as dpn_main
from metric.checkpoint import CheckpointError, load_version, save_version, version_path
from metric.encoder import EncoderConfig, build_encoder
from sim.dataset import Dataset
from trainer.point_weights import fit_episodes, motion_weights, weighted_encoder
from trainer.run_state import STATE_JSON
from trainer.train import main

SIZE = 32
CONFIG = EncoderConfig(image_size=SIZE, channels=(8, 8, 8, 8))


@pytest.fixture(scope="module")
def reacher(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data") / "reacher"
    assert (
        sim.collect.main(["--env", "reacher", "--episodes", "30", "--size", str(SIZE), "--out", str(out)])
        == 0
    )
    return out


def episodes_of(data: Path) -> np.ndarray:
    return Dataset.open(data).load()["images"][:20]  # [E, T+1, S, S, 3]


def test_weights_follow_each_points_motion_per_step(reacher: Path) -> None:
    torch.manual_seed(0)
    encoder = build_encoder(CONFIG).eval()
    episodes = episodes_of(reacher)
    with torch.no_grad():
        points = encoder(torch.from_numpy(episodes.reshape(-1, SIZE, SIZE, 3))).double()
    points = points.view(*episodes.shape[:2], -1, 2)
    motion = (points[:, 1:] - points[:, :-1]).norm(dim=-1).mean(dim=(0, 1))
    weights = motion_weights(encoder, episodes, power=3.0)
    assert weights.shape == (8,)
    assert torch.equal(weights.argsort(), motion.argsort())  # more motion, more weight
    shape = (motion / motion.max()) ** 3
    assert torch.allclose(weights.double() / weights.max(), shape, rtol=1e-5)
    # The summed squared motion per step is kept, so the reward's scale is too.
    assert float(((weights * motion) ** 2).sum()) == pytest.approx(float((motion**2).sum()), rel=1e-5)
    # Motion is per step within an episode: frames shuffled across episodes would move far more.
    assert not torch.allclose(weights, motion_weights(encoder, episodes.swapaxes(0, 1), power=3.0))
    assert torch.all(motion_weights(encoder, episodes, power=0.0) == 1.0)
    with pytest.raises(ValueError, match="no step"):
        motion_weights(encoder, episodes[:, :1], power=1.0)
    with pytest.raises(ValueError, match="do not move"):
        motion_weights(encoder, np.repeat(episodes[:, :1], 3, axis=1), power=1.0)


def test_weighted_encoder_scales_each_point_and_round_trips(reacher: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    encoder = build_encoder(CONFIG).eval()
    weights = torch.linspace(0.1, 1.0, 8)
    weighted, config = weighted_encoder(encoder, CONFIG, weights)
    assert config.point_weights and not CONFIG.point_weights
    frames = torch.from_numpy(episodes_of(reacher)[0, :5])
    with torch.no_grad():
        plain, scaled = encoder(frames), weighted(frames)
    assert torch.allclose(scaled, (plain.view(5, -1, 2) * weights[:, None]).flatten(1))
    assert encoder.point_weights is None  # the trained encoder is left as it was
    manifest = save_version(tmp_path, "w", weighted, config, "dpn")
    folder = version_path(tmp_path, "w", manifest.version)
    loaded = load_version(folder)
    assert loaded.manifest.architecture["point_weights"] is True
    with torch.no_grad():
        assert torch.equal(loaded.encoder(frames), scaled)
    # The weights are in the weights file, so its sha256 covers them: a changed weight is refused.
    tensors = load_file(str(folder / "encoder.safetensors"))
    tensors["point_weights"] = torch.ones(8)
    save_file(tensors, str(folder / "encoder.safetensors"))
    with pytest.raises(CheckpointError, match="sha256"):
        load_version(folder)


def test_point_weights_need_feature_points() -> None:
    with pytest.raises(ValueError, match="point_weights"):
        EncoderConfig(image_size=SIZE, head_dim=4, point_weights=True)
    with pytest.raises(ValueError, match="point_weights"):
        EncoderConfig(kind="pixel", image_size=SIZE, point_weights=True)
    vae_like = EncoderConfig(image_size=SIZE, channels=(8, 8, 8, 8), head_dim=4)
    with pytest.raises(ValueError, match="feature points"):
        weighted_encoder(build_encoder(vae_like), vae_like, torch.ones(8))


def train_args(data: Path, tmp: Path, *extra: str) -> list[str]:
    return [
        "--data", str(data), "--repo", str(tmp / "models"), "--name", "reach", "--out", str(tmp / "run"),
        "--preset", "tiny", "--steps", "10", "--val-every", "10", "--val-segments", "16", *extra,
    ]  # fmt: skip


def test_train_exports_motion_weights_and_resume_refits_them(reacher: Path, tmp_path: Path) -> None:
    assert main(train_args(reacher, tmp_path, "--point-motion-power", "2")) == 0
    first = load_version(version_path(tmp_path / "models", "reach", 1))
    assert first.manifest.architecture["point_weights"] is True
    assert first.manifest.training_config["point_motion_power"] == 2.0
    # The weights are the trained encoder's motion over the training episodes' steps.
    dataset = Dataset.open(reacher)
    train_idx, _ = dataset.split(0.1, 0)
    fit = fit_episodes(dataset.load()["images"], train_idx)
    plain = build_encoder(EncoderConfig.from_dict({**first.manifest.architecture, "point_weights": False}))
    state = {k: v for k, v in first.encoder.state_dict().items() if k != "point_weights"}
    plain.load_state_dict(state)
    assert torch.allclose(first.encoder.point_weights, motion_weights(plain, fit, 2.0))
    # A finished run re-exported with another power: a new version, same training, other weights.
    assert main(train_args(reacher, tmp_path, "--point-motion-power", "6", "--resume")) == 0
    second = load_version(version_path(tmp_path / "models", "reach", 2))
    assert second.manifest.steps_trained == 10
    first_shape = first.encoder.point_weights / first.encoder.point_weights.max()
    second_shape = second.encoder.point_weights / second.encoder.point_weights.max()
    assert torch.allclose(second_shape, first_shape**3, rtol=1e-4)
    assert json.loads((tmp_path / "run" / STATE_JSON).read_text())["step"] == 10


def test_tiny_and_baselines_export_plain_points(reacher: Path, tmp_path: Path) -> None:
    assert main(train_args(reacher, tmp_path)) == 0
    assert (
        load_version(version_path(tmp_path / "models", "reach", 1)).manifest.architecture["point_weights"]
        is False
    )


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--point-motion-power", "-1"], "--point-motion-power"),
        (["--method", "vae", "--point-motion-power", "4"], "--point-motion-power"),
        (["--encoder.point-weights"], "--encoder.point-weights"),
    ],
)
def test_bad_point_weight_options_are_refused(
    reacher: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], field: str
) -> None:
    assert dpn_main(["train", *train_args(reacher, tmp_path, *extra)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err and "Traceback" not in err
    assert not (tmp_path / "models").exists()


def test_a_run_saved_before_point_weights_existed_is_re_exported_with_them(
    reacher: Path, tmp_path: Path
) -> None:
    assert main(train_args(reacher, tmp_path)) == 0
    state = tmp_path / "run" / STATE_JSON
    meta = json.loads(state.read_text())
    del meta["config"]["encoder"]["point_weights"]  # as states written before the field existed
    state.write_text(json.dumps(meta))
    assert main(train_args(reacher, tmp_path, "--point-motion-power", "4", "--resume")) == 0
    exported = load_version(version_path(tmp_path / "models", "reach", 2))
    assert exported.manifest.architecture["point_weights"] is True
    assert exported.manifest.steps_trained == 10
