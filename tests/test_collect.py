"""`dpn collect`: a tiny dataset round trip, worker-count independence and every bad input."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sim.collect import collect_episode, main
from sim.dataset import MANIFEST, Dataset, DatasetError
from sim.reacher import FOREARM, RANDOM_TARGET_RADII, UPPER_ARM, ReacherEnv

TINY = ["--episodes", "6", "--length", "4", "--size", "32", "--shard-episodes", "4", "--seed", "3"]


def _collect(out: Path, *extra: str) -> int:
    return main([*TINY, "--out", str(out), *extra])


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("collect") / "reacher"
    assert _collect(out) == 0
    return out


@pytest.fixture
def copy(dataset: Path, tmp_path: Path) -> Path:
    """A private copy of the module's dataset for tests that damage it."""
    return Path(shutil.copytree(dataset, tmp_path / "copy"))


def test_round_trip(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ds = Dataset.open(dataset)
    meta = ds.manifest
    assert (meta["env"], meta["env_id"], meta["episodes"]) == ("reacher", "dpn/Reacher-v0", 6)
    assert (meta["length"], meta["image_size"], meta["env_kwargs"]) == (
        4,
        32,
        {"task": None, "image_size": 32},
    )
    assert (meta["action_dim"], meta["state_dim"], meta["seed"]) == (2, 4, 3)
    assert len(meta["shards"]) == 2
    eps = ds.load()
    assert eps["images"].shape == (6, 5, 32, 32, 3) and eps["images"].dtype == np.uint8
    assert eps["actions"].shape == (6, 4, 2) and eps["actions"].dtype == np.float32
    assert eps["states"].shape == (6, 5, 4) and eps["states"].dtype == np.float32
    assert eps["true_pos"].shape == (6, 5, 1, 2) and eps["true_pos"].dtype == np.float32
    assert eps["target_pos"].shape == (6, 2)
    assert np.abs(eps["actions"]).max() <= 1.0
    # Frames start at rest and the fingertip is where the joint angles put it.
    np.testing.assert_array_equal(eps["states"][:, 0, 2:], 0.0)
    q0, q1 = eps["states"][..., 0], eps["states"][..., 1]
    tip = np.stack(
        [
            UPPER_ARM * np.cos(q0) + FOREARM * np.cos(q0 + q1),
            UPPER_ARM * np.sin(q0) + FOREARM * np.sin(q0 + q1),
        ],
        axis=-1,
    )
    np.testing.assert_allclose(eps["true_pos"][:, :, 0], tip, atol=1e-5)
    # A random target per episode, fixed within it.
    radii = np.linalg.norm(eps["target_pos"], axis=1)
    assert np.all((radii >= RANDOM_TARGET_RADII[0] - 1e-6) & (radii <= RANDOM_TARGET_RADII[1] + 1e-6))
    assert len({tuple(t) for t in eps["target_pos"]}) == 6
    # Episode i is exactly what (seed, i) generates, independent of anything else.
    env = ReacherEnv(image_size=32)
    again = collect_episode(env, seed=3, index=5, length=4)
    env.close()
    for name, array in again.items():
        np.testing.assert_array_equal(eps[name][5], array)
    train, val = ds.split(val_fraction=0.2, seed=0)
    assert sorted([*train, *val]) == list(range(6))


def test_summary_is_printed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    assert main(["--episodes", "2", "--length", "2", "--size", "16", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert (
        str(out.resolve()) in printed
        and "2 episodes" in printed
        and "6 frames" in printed
        and "on disk" in printed
    )


def test_workers_do_not_change_the_data(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "two-workers"
    assert _collect(out, "--workers", "2") == 0
    ours, theirs = _digests(dataset), _digests(out)
    shards = [name for name in ours if name.startswith("shard-")]
    assert shards and all(ours[name] == theirs[name] for name in shards)
    assert set(ours) == set(theirs)


def _assert_one_line_error(capsys: pytest.CaptureFixture[str], *needles: str) -> None:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("dpn collect: error:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_non_empty_out_without_overwrite_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    assert _collect(out) == 2
    _assert_one_line_error(capsys, str(out), "--overwrite")
    assert [p.name for p in out.iterdir()] == ["keep.txt"] and (out / "keep.txt").read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy"]  # no staging left behind


def test_existing_dataset_is_untouched_without_overwrite(
    copy: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = _digests(copy)
    assert main(["--episodes", "2", "--length", "2", "--size", "16", "--out", str(copy)]) == 2
    _assert_one_line_error(capsys, "not empty")
    assert _digests(copy) == before


def test_overwrite_replaces_a_dataset(copy: Path) -> None:
    before = _digests(copy)
    assert main(["--episodes", "3", "--length", "2", "--size", "16", "--out", str(copy), "--overwrite"]) == 0
    ds = Dataset.open(copy)
    assert ds.manifest["episodes"] == 3 and ds.manifest["image_size"] == 16
    assert _digests(copy).keys() != before.keys() or _digests(copy) != before
    assert sorted(p.name for p in copy.parent.iterdir()) == ["copy"]  # no .old or staging left


def test_overwrite_refuses_a_folder_that_is_not_a_dataset(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    assert _collect(tmp_path, "--overwrite") == 2
    _assert_one_line_error(capsys, "not a dataset folder")
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_missing_shard_is_named(copy: Path) -> None:
    (copy / "shard-00001.npz").unlink()
    with pytest.raises(DatasetError, match=r"shard-00001\.npz"):
        Dataset.open(copy)


def test_corrupt_shard_is_named(copy: Path) -> None:
    shard = copy / "shard-00000.npz"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 8] = bytes(
        b ^ 0xFF for b in data[len(data) // 2 : len(data) // 2 + 8]
    )
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"shard-00000\.npz"):
        Dataset.open(copy)


def test_manifest_mismatch_is_named(copy: Path) -> None:
    manifest = json.loads((copy / MANIFEST).read_text())
    manifest["episodes"] += 1
    (copy / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match=MANIFEST):
        Dataset.open(copy)


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        (["--episodes", "0"], "--episodes"),
        (["--length", "0"], "--length"),
        (["--size", "8"], "--size"),
        (["--size", "129"], "--size"),
        (["--workers", "0"], "--workers"),
        (["--shard-episodes", "0"], "--shard-episodes"),
        (["--seed", "-1"], "--seed"),
        (["--env", "cartpole"], "reacher"),
    ],
)
def test_bad_values_are_one_line_errors(
    flags: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "never"
    assert main(["--out", str(out), *flags]) == 2
    _assert_one_line_error(capsys, needle)
    assert not out.exists()


def test_unparseable_flag_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--episodes", "many", "--out", str(tmp_path / "x")]) == 2
    assert "Traceback" not in capsys.readouterr().err
