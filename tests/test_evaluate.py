"""`dpn eval-metric`: the Spearman columns mean what they say, the CLI writes its files, bad input exits 2."""

from __future__ import annotations

import json
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from metric.checkpoint import WEIGHTS, save_version
from metric.encoder import EncoderConfig, build_encoder
from metric.reward import distance
from sim import collect
from sim.dataset import Dataset
from trainer import eval_plots
from trainer.evaluate import arm_pose_truth, main, select_true_pos
from trainer.rank_scores import (
    EvalError,
    EvalFrames,
    MetricModel,
    eval_frames,
    metric_distance_fn,
    sample_pair_sets,
    spearman_scores,
    spearman_table,
    true_distance_fn,
)

SIZE = 32
CONV = EncoderConfig(image_size=SIZE, channels=(8, 8), strides=(2, 1))
PIXEL = EncoderConfig(kind="pixel", image_size=SIZE)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "reacher"
    assert collect.main(["--env", "reacher", "--episodes", "40", "--size", str(SIZE), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def held_out(data: Path) -> tuple[dict[str, np.ndarray], np.ndarray, EvalFrames]:
    dataset = Dataset.open(data)
    episodes = dataset.load()
    _, val = dataset.split(0.25, 0)
    return episodes, val, eval_frames(episodes, val)


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    repo = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    save_version(repo, "pixel", build_encoder(PIXEL), PIXEL, method="pixel", reward_reduction="mean")
    save_version(repo, "conv", build_encoder(CONV), CONV, method="dpn", steps_trained=12)
    save_version(repo, "conv", build_encoder(CONV), CONV, method="dpn", steps_trained=30)
    small = EncoderConfig(image_size=16, channels=(4,), strides=(1,))
    save_version(repo, "small", build_encoder(small), small, method="vae")
    return repo


def test_true_distance_as_metric_ranks_perfectly_and_noise_ranks_nothing(held_out: tuple) -> None:
    _, _, frames = held_out
    sets = sample_pair_sets(frames, 2000, 5, np.random.default_rng(0))
    truth = true_distance_fn(frames)
    perfect = spearman_scores(truth, truth, len(frames.images), sets)
    assert perfect["pairs"] == pytest.approx(1.0) and perfect["local"] == pytest.approx(1.0)
    assert perfect["goals"] == pytest.approx(1.0) and perfect["goals_std"] == pytest.approx(0.0, abs=1e-12)
    # A monotone transform of the truth ranks the same: Spearman is about order only.
    squared = spearman_scores(lambda a, b: truth(a, b) ** 2 + 3.0, truth, len(frames.images), sets)
    assert squared["pairs"] == pytest.approx(1.0)
    noise_rng = np.random.default_rng(1)
    noise = spearman_scores(lambda a, b: noise_rng.random(len(a)), truth, len(frames.images), sets)
    assert abs(noise["pairs"]) < 0.1 and abs(noise["goals"]) < 0.15 and abs(noise["local"]) < 0.1
    # Reversed ranks give -1: the sign is not folded away.
    reverse = spearman_scores(lambda a, b: -truth(a, b), truth, len(frames.images), sets)
    assert reverse["pairs"] == pytest.approx(-1.0)


def test_progress_follows_the_truths_change_and_its_signal_is_in_reward_units(held_out: tuple) -> None:
    _, _, frames = held_out
    sets = sample_pair_sets(frames, 500, 5, np.random.default_rng(0))
    truth = true_distance_fn(frames)
    n = len(frames.images)
    perfect = spearman_scores(truth, truth, n, sets)
    first, second = sets.steps
    change = [
        truth(second, np.full_like(second, g)) - truth(first, np.full_like(first, g)) for g in sets.goals
    ]
    assert perfect["progress"] == pytest.approx(1.0)
    assert perfect["progress_signal"] == pytest.approx(np.mean([np.std(c) for c in change]))
    # Ten times the reward: the same ranks, ten times the signal SAC sees.
    scaled = spearman_scores(lambda a, b: 10 * truth(a, b), truth, n, sets)
    assert scaled["progress"] == pytest.approx(1.0)
    assert scaled["progress_signal"] == pytest.approx(10 * perfect["progress_signal"])
    # A distance that moves every step but not with the truth: no progress, no signal.
    noise = np.random.default_rng(2).random(n) * 10 * perfect["progress_signal"]
    unrelated = spearman_scores(lambda a, b: np.abs(noise[a] - noise[b]), truth, n, sets)
    assert abs(unrelated["progress"]) < 0.15
    # (its per-step changes are ~4x the truth's; a hundred transitions leave some covariance by chance)
    assert abs(unrelated["progress_signal"]) < 0.5 * perfect["progress_signal"]
    # The truth buried under the same noise: the ranks of the changes suffer, while the signal is the
    # truth's plus the noise's chance covariance (it adds), not diluted by the noise's size.
    buried = spearman_scores(lambda a, b: truth(a, b) + np.abs(noise[a] - noise[b]), truth, n, sets)
    assert 0.1 < buried["progress"] < perfect["progress"] - 0.2
    expected = perfect["progress_signal"] + unrelated["progress_signal"]
    assert buried["progress_signal"] == pytest.approx(expected, rel=1e-6)


def test_pair_sets_are_what_the_columns_claim(held_out: tuple) -> None:
    _, _, frames = held_out
    sets = sample_pair_sets(frames, 500, 4, np.random.default_rng(3))
    a, b = sets.pairs
    assert (a != b).all()
    first, second = sets.local
    assert (frames.episode[first] == frames.episode[second]).all()
    assert set(np.unique(frames.step[second] - frames.step[first])) <= {1, 2, 3}
    assert len(set(sets.goals.tolist())) == 4
    before, after = sets.steps
    assert (frames.episode[before] == frames.episode[after]).all()
    assert (frames.step[after] - frames.step[before] == 1).all()
    assert len(before) == len(frames.images) // frames.frames_per_episode * (frames.frames_per_episode - 1)


def test_encoder_distance_is_the_reward_distance(held_out: tuple) -> None:
    episodes, val, frames = held_out
    model = MetricModel(build_encoder(PIXEL), 0.85, "mean")
    dist = metric_distance_fn(model, frames.images, batch_size=7)  # batches that don't divide N
    a, b = np.array([0, 5, 9]), np.array([3, 3, 20])
    x = torch.from_numpy(frames.images).float() / 255.0
    expected = distance(x[a].flatten(1), x[b].flatten(1), 0.85, "mean").numpy()
    np.testing.assert_allclose(dist(a, b), expected, rtol=1e-5)
    table = spearman_table({"pixel": model}, episodes, val, n_pairs=300, n_goals=2)
    assert set(table["pixel"]) == {"pairs", "goals", "goals_std", "local", "progress", "progress_signal"}
    assert 0.0 < table["pixel"]["local"] <= 1.0


def test_sorted_frame_trajectories_approach_the_goal(held_out: tuple) -> None:
    episodes, val, _ = held_out
    trajs = eval_plots.sorted_frame_trajectories(episodes, val, 2, 10, np.random.default_rng(0))
    for t in trajs:
        assert len(t.images) == len(t.true_distance) == 11
        assert (np.diff(t.true_distance) <= 1e-9).all() and t.true_distance[-1] == 0.0
        np.testing.assert_array_equal(t.images[-1], t.goal_image)


def test_reacher_rollouts_reach_the_goal_frame(data: Path, held_out: tuple) -> None:
    episodes, val, _ = held_out
    meta = Dataset.open(data).manifest
    (t,) = eval_plots.approach_trajectories(meta, episodes, val, 1, 25, np.random.default_rng(0))
    assert t.source == "reacher rollout"
    assert t.true_distance[-1] < 0.1 * t.true_distance[0]
    # The final rendered frame is (nearly) the held-out goal frame: same env, same block.
    assert np.abs(t.images[-1].astype(int) - t.goal_image.astype(int)).mean() < 2.0


def test_plot_colours_follow_the_method_and_styles_the_model() -> None:
    methods = ["dpn"] * 6 + ["inverse"] * 3 + ["vae"] * 3 + ["pixel", "control"]
    styles = eval_plots.line_styles(methods)
    colour = {m: {c for (c, _), mm in zip(styles, methods, strict=True) if mm == m} for m in methods}
    assert all(len(c) == 1 for c in colour.values())  # one colour per method ...
    assert len({c for cs in colour.values() for c in cs}) == 5  # ... and no two methods share one
    dpn_styles = [s for (_, s), m in zip(styles, methods, strict=True) if m == "dpn"]
    assert len({str(s) for s in dpn_styles}) == 6  # its six models each get their own line style


def test_cli_writes_table_json_and_plot(
    data: Path, repo: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "eval"
    argv = [
        "--repo",
        str(repo),
        "--names",
        f"conv:1,pixel:1,{repo / 'conv' / '2'}",
        "--data",
        str(data),
        "--out",
        str(out),
    ]
    assert (
        main([*argv, "--pairs", "300", "--goals", "2", "--trajectories", "2", "--val-fraction", "0.25"]) == 0
    )
    printed = capsys.readouterr().out
    table = (out / "metric_table.md").read_text()
    assert "| dpn | conv:1 | 16 | 12 |" in table and "| dpn | conv:2 | 16 | 30 |" in table
    assert "| pixel | pixel:1 |" in table and "control" in table and "control" in printed
    assert "Mean ± std over the models of each method" in table and "| dpn | 2 |" in table
    report = json.loads((out / "metrics.json").read_text())
    assert [r["method"] for r in report["rows"]] == ["dpn", "pixel", "dpn", "control"]
    dpn_rows = [r["spearman"]["pairs"] for r in report["rows"] if r["method"] == "dpn"]
    assert report["by_method"]["dpn"]["pairs"]["mean"] == pytest.approx(np.mean(dpn_rows))
    for row in report["rows"]:
        assert set(row["spearman"]) == {"pairs", "goals", "goals_std", "local", "progress", "progress_signal"}
    assert report["split"]["val_fraction"] == 0.25
    assert len(report["trajectories"]["true_distance"]) == 2
    assert (out / "metric_along_trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_arm_pose_truth_scores_against_the_whole_arm(
    data: Path, repo: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    common = [
        "--repo",
        str(repo),
        "--names",
        "pixel:1",
        "--data",
        str(data),
        "--pairs",
        "300",
        "--goals",
        "2",
    ]
    argv = [*common, "--trajectories", "1", "--no-control"]
    assert main([*argv, "--out", str(tmp_path / "tip")]) == 0
    assert main([*argv, "--truth", "arm-pose", "--out", str(tmp_path / "arm")]) == 0
    capsys.readouterr()
    tip = json.loads((tmp_path / "tip" / "metrics.json").read_text())
    arm = json.loads((tmp_path / "arm" / "metrics.json").read_text())
    assert arm["true_pos"] == ["arm pose (16 points along both links)"] and tip["true_pos"] == ["fingertip"]
    assert "true distance: arm pose" in (tmp_path / "arm" / "metric_table.md").read_text()
    # Same model, same pairs, another truth: the scores move.
    assert arm["rows"][0]["spearman"]["pairs"] != tip["rows"][0]["spearman"]["pairs"]


def test_arm_pose_truth_is_for_reacher_alone() -> None:
    episodes = {"states": np.zeros((2, 3, 4), np.float32), "true_pos": np.zeros((2, 3, 1, 2), np.float32)}
    picked, names = arm_pose_truth(episodes, {"env": "reacher"}, "")
    assert picked["true_pos"].shape == (2, 3, 16, 2) and len(names) == 1
    with pytest.raises(EvalError, match="only for reacher datasets, this one is 'pusher'"):
        arm_pose_truth(episodes, {"env": "pusher"}, "")
    with pytest.raises(EvalError, match="leave out --true-pos"):
        arm_pose_truth(episodes, {"env": "reacher"}, "fingertip")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--names", "nope"], "no model 'nope'"),
        (["--names", "elsewhere/nope"], "no model 'nope' in elsewhere"),
        (["--names", "conv:9"], "has no version 9"),
        (["--names", "conv:x"], "positive integer"),
        (["--names", ","], "at least one model"),
        (["--names", "small"], "takes 16px frames"),
        (["--names", "conv", "--pairs", "0"], "--pairs must be >= 1"),
        (["--names", "conv", "--val-fraction", "1.5"], "--val-fraction"),
        (
            ["--names", "conv", "--true-pos", "elbow"],
            "--true-pos: ['elbow'] not in this dataset's true points",
        ),
        (["--names", "conv", "--true-pos", "fingertip,fingertip"], "repeats a point"),
    ],
)
def test_bad_input_exits_2_naming_the_problem(
    data: Path, repo: Path, tmp_path: Path, capsys: pytest.CaptureFixture, args: list[str], message: str
) -> None:
    code = main(["--repo", str(repo), "--data", str(data), "--out", str(tmp_path), *args])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_missing_repo_data_and_corrupt_version_exit_2(
    data: Path, repo: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    assert main(["--repo", str(tmp_path / "absent"), "--names", "conv", "--data", str(data)]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert main(["--repo", str(repo), "--names", "conv", "--data", str(tmp_path / "nodata")]) == 2
    assert "--data" in capsys.readouterr().err
    assert main(["--repo", str(repo), "--names", "conv"]) == 2
    assert "--data: required" in capsys.readouterr().err
    broken = tmp_path / "broken"
    save_version(broken, "conv", build_encoder(CONV), CONV, method="dpn")
    weights = broken / "conv" / "1" / WEIGHTS
    weights.write_bytes(weights.read_bytes()[:-10])
    assert main(["--repo", str(broken), "--names", "conv", "--data", str(data)]) == 2
    err = capsys.readouterr().err
    assert "conv/1 cannot be loaded" in err and "sha256" in err


def test_true_pos_keeps_only_the_named_points() -> None:
    """On a two-object scene the true distance can follow one object only (pusher: the target)."""
    rng = np.random.default_rng(0)
    episodes = {"true_pos": rng.normal(size=(3, 4, 2, 2)), "images": np.zeros((3, 4, 1, 1, 3), np.uint8)}
    manifest = {"true_pos_names": ["target", "distractor"]}
    picked, names = select_true_pos(episodes, manifest, "distractor")
    assert names == ["distractor"] and picked["true_pos"].shape == (3, 4, 1, 2)
    np.testing.assert_array_equal(picked["true_pos"][:, :, 0], episodes["true_pos"][:, :, 1])
    everything, all_names = select_true_pos(episodes, manifest, "")
    assert all_names == ["target", "distractor"] and everything["true_pos"] is not episodes["true_pos"]
    np.testing.assert_array_equal(everything["true_pos"], episodes["true_pos"])


def test_models_that_held_out_different_episodes_are_not_scored_together(
    data: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    repo = tmp_path / "models"
    for name, split_seed in (("a", 0), ("b", 1)):
        config = {"val_fraction": 0.25, "split_seed": split_seed, "seed": 0}
        save_version(
            repo, name, build_encoder(CONV), CONV, method="dpn", steps_trained=5, training_config=config
        )
    argv = ["--repo", str(repo), "--data", str(data), "--out", str(tmp_path / "out"), "--names", "a,b"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--split-seed" in err and "'a:1': (0.25, 0)" in err and "'b:1': (0.25, 1)" in err
    # Chosen explicitly, the split is the user's call.
    assert main([*argv, "--split-seed", "0", "--val-fraction", "0.25", "--goals", "2"]) == 0


def _ceiling_script() -> types.ModuleType:
    """docs/reacher_metric_ceiling.py, a script rather than a package module, loaded from its path."""
    from tests.utils.scripts import load_script

    return load_script("docs/reacher_metric_ceiling.py")


def test_point_norms_of_the_ceiling_script_reduce_per_point_displacements() -> None:
    """docs/reacher_metric_ceiling.py --point-norms (docs/ablations/point_norms.md): latents are
    (x0, y0, x1, y1, ...) feature points, and each reduction works on each point's displacement."""
    script = _ceiling_script()
    # Point 0 moves by (3, 4) -> 5, point 1 by (0, 1) -> 1; interleaved x, y as the soft-argmax emits.
    diff = torch.tensor([[3.0, 4.0, 0.0, 1.0]], dtype=torch.float64)
    reductions = script.REDUCTIONS
    assert reductions["largest point"](diff).item() == pytest.approx(5.0)
    assert reductions["point p = 2"](diff).item() == pytest.approx(26**0.5)
    assert reductions["point p = 4"](diff).item() == pytest.approx((5**4 + 1) ** 0.25)
    assert reductions["Huber sum (served)"] is None  # the model's own manifest distance


def test_principal_axes_of_the_ceiling_script_find_the_latent_plane() -> None:
    """docs/reacher_metric_ceiling.py --pca (docs/ablations/latent_shape.md): a latent that varies in
    one plane of 4 dims has two principal axes spanning it, largest first, and distance in them ignores
    the other dims."""
    script = _ceiling_script()
    g = torch.Generator().manual_seed(0)
    plane = torch.randn(500, 2, generator=g, dtype=torch.float64) * torch.tensor(
        [3.0, 1.0], dtype=torch.float64
    )
    emb = torch.cat([plane, 0.01 * torch.randn(500, 2, generator=g, dtype=torch.float64)], dim=1)
    axes, spectrum = script.principal_axes(emb)
    assert spectrum[0] == pytest.approx(1.0) and 0.05 < spectrum[1] < 0.2 and spectrum[2] < 1e-3
    assert abs(axes[0, 0].item()) > 0.99  # the widest direction first
    diff = torch.tensor([[0.0, 0.0, 5.0, 5.0], [3.0, 4.0, 0.0, 0.0]], dtype=torch.float64)
    dist = script.project_norm(diff, axes[:, :2])
    assert dist[0].item() < 0.1 and dist[1].item() == pytest.approx(5.0, abs=1e-3)


def test_linear_fit_census_tells_arm_points_from_others() -> None:
    """docs/reacher_metric_ceiling.py --pca (docs/ablations/latent_shape.md): a point on the forearm fits
    the elbow and fingertip positions linearly (R² ~1); a point that follows a joint angle does not;
    still points are left out."""
    script = _ceiling_script()
    q = np.random.default_rng(0).uniform(-np.pi, np.pi, size=(400, 2))
    elbow = np.stack([np.cos(q[:, 0]), np.sin(q[:, 0])], axis=1)
    tip = elbow + np.stack([np.cos(q.sum(1)), np.sin(q.sum(1))], axis=1)
    forearm = 0.3 * elbow + 0.7 * tip
    angle_point = np.stack([q[:, 1] / np.pi, np.zeros(len(q))], axis=1)  # moves with the elbow's angle
    still = np.full((len(q), 2), 0.5)
    emb = np.concatenate([forearm, angle_point, still], axis=1)
    r2 = script.linear_fit_r2(emb, np.concatenate([elbow, tip], axis=1))
    assert len(r2) == 2 and r2[0] > 0.999 and r2[1] < 0.5
