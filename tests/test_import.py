"""`dpn import`: recorded folders (mp4 and PNG episodes) into datasets that train and evaluate, and
every bad folder refused with the file named and nothing written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from PIL import Image

from sim.dataset import Dataset
from sim.importer import main

T, A = 4, 2  # actions per recorded episode, action size


def frames(rng: np.random.Generator, n: int = T + 1, h: int = 32, w: int = 48) -> np.ndarray:
    """Smooth frames (a bright square moving right) that survive video compression recognisably."""
    out = np.full((n, h, w, 3), 40, np.uint8)
    x0 = int(rng.integers(0, w - 20))
    for t in range(n):
        out[t, 8:24, x0 + 2 * t : x0 + 2 * t + 12] = (220, 60, 60)
    return out


def write_episode(folder: Path, kind: str, rng: np.random.Generator, **parts: np.ndarray) -> None:
    folder.mkdir(parents=True)
    video = parts.get("frames", frames(rng))
    if kind == "mp4":
        iio.imwrite(folder / "frames.mp4", video, plugin="FFMPEG", fps=10, macro_block_size=16)
    elif kind == "png":
        (folder / "frames").mkdir()
        for t, frame in enumerate(video):
            Image.fromarray(frame).save(folder / "frames" / f"{t:04d}.png")
    else:
        np.savez(folder / "frames.npz", frames=video)
    actions = parts.get("actions", rng.uniform(-0.5, 0.5, (len(video) - 1, A)))
    np.savetxt(folder / "actions.csv", actions, delimiter=",", header="dx,dy", comments="")
    np.save(folder / "states.npy", parts.get("states", rng.normal(size=(len(video), 3)).astype(np.float32)))
    np.save(folder / "true_pos.npy", parts.get("true_pos", rng.normal(size=(len(video), 1, 3))))


def recorded(root: Path, kinds: tuple[str, ...] = ("mp4", "png", "npz", "png")) -> Path:
    rng = np.random.default_rng(0)
    for i, kind in enumerate(kinds):
        write_episode(root / f"ep{i:03d}", kind, rng)
    (root / "meta.json").write_text(json.dumps({"true_pos_names": ["gripper"], "dt": 0.1}))
    return root


def test_mp4_png_and_npz_episodes_become_one_dataset(tmp_path: Path) -> None:
    src = recorded(tmp_path / "src")
    assert main([str(src), "--out", str(tmp_path / "ds"), "--size", "24"]) == 0
    ds = Dataset.open(tmp_path / "ds")
    meta = ds.manifest
    assert (meta["env"], meta["episodes"], meta["length"], meta["image_size"]) == ("import", 4, T, 24)
    assert (meta["rendered_size"], meta["action_dim"], meta["state_dim"]) == ([32, 48], A, 3)
    assert (meta["true_pos_names"], meta["true_pos_dim"], meta["dt"]) == (["gripper"], 3, 0.1)
    assert meta["source"]["frames"] == ["frames", "frames.mp4", "frames.npz"]
    eps = ds.load()
    assert eps["images"].shape == (4, T + 1, 24, 24, 3) and eps["true_pos"].shape == (4, T + 1, 1, 3)
    # Actions scaled to [-1, 1] by their range over the data, which the manifest records.
    assert eps["actions"].min() == pytest.approx(-1.0) and eps["actions"].max() == pytest.approx(1.0)
    raw = np.loadtxt(src / "ep001" / "actions.csv", delimiter=",", skiprows=1)
    low, high = np.array(meta["action_scale"]["low"]), np.array(meta["action_scale"]["high"])
    np.testing.assert_allclose(low + (eps["actions"][1] + 1) / 2 * (high - low), raw, atol=1e-5)
    # The decoded video is the recorded one (up to compression) and the PNGs exactly, after the resize.
    png = np.asarray(Image.open(src / "ep001" / "frames" / "0002.png"))
    from sim.gym_env import to_square

    np.testing.assert_array_equal(eps["images"][1, 2], to_square(png, 24))
    mp4 = frames(np.random.default_rng(0))  # ep000 is the first drawn from the same generator
    assert np.abs(eps["images"][0].astype(int) - np.stack([to_square(f, 24) for f in mp4])).mean() < 8


def test_imported_dataset_trains_every_method_and_evaluates(tmp_path: Path) -> None:
    from trainer.evaluate import main as eval_main
    from trainer.train import main as train_main

    src = recorded(tmp_path / "src", kinds=("png",) * 6)
    data = tmp_path / "ds"
    assert main([str(src), "--out", str(data), "--size", "24"]) == 0
    repo = tmp_path / "models"
    for method in ("dpn", "inverse", "vae", "pixel", "temporal"):
        args = ["--preset", "tiny", "--method", method, "--data", str(data), "--repo", str(repo)]
        assert train_main([*args, "--steps", "2", "--out", str(tmp_path / method)]) == 0, method
    out = tmp_path / "eval"
    code = eval_main(["--names", "dpn,pixel", "--repo", str(repo), "--data", str(data), "--out", str(out),
                      "--pairs", "40", "--goals", "2", "--trajectories", "1", "--trajectory-steps", "3"])  # fmt: skip
    assert code == 0
    report = json.loads((out / "metrics.json").read_text())
    assert report["true_pos"] == ["gripper"] and len(report["rows"]) == 3  # dpn, pixel, control


def test_length_cuts_recordings_into_windows(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    write_episode(tmp_path / "src" / "long", "png", rng, frames=frames(rng, n=10))
    write_episode(tmp_path / "src" / "short", "png", rng, frames=frames(rng, n=4))
    assert main([str(tmp_path / "src"), "--out", str(tmp_path / "ds"), "--size", "16", "--length", "3"]) == 0
    ds = Dataset.open(tmp_path / "ds")
    assert (ds.manifest["episodes"], ds.manifest["length"]) == (4, 3)  # 9 actions -> 3 windows, 3 -> 1
    assert ds.load()["images"].shape == (4, 4, 16, 16, 3)


def _break(src: Path, case: str) -> str:
    """Damage a good recorded folder one way; returns the text the error must contain."""
    ep = src / "ep001"
    if case == "frame count":
        np.savetxt(ep / "actions.csv", np.zeros((T + 1, A)), delimiter=",")
        return f"{ep / 'frames'}: {T + 1} frames for {T + 1} actions"
    if case == "image size":
        shutil.rmtree(ep / "frames")
        write_pngs = frames(np.random.default_rng(0), h=40, w=48)
        (ep / "frames").mkdir()
        for t, frame in enumerate(write_pngs):
            Image.fromarray(frame).save(ep / "frames" / f"{t:04d}.png")
        return "image size (HxW) (40, 48)"
    if case == "size within an episode":
        Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(ep / "frames" / "0003.png")
        return f"{ep / 'frames' / '0003.png'}: frame is 8x8"
    if case == "non-finite action":
        actions = np.zeros((T, A))
        actions[2, 1] = np.nan
        np.save(ep / "actions.npy", actions)
        (ep / "actions.csv").unlink()
        return f"{ep / 'actions.npy'}: row 2 holds a non-finite value"
    if case == "no actions":
        (ep / "actions.csv").unlink()
        return f"{ep}: no actions"
    if case == "two frame sources":
        np.savez(ep / "frames.npz", frames=frames(np.random.default_rng(0)))
        return "has frames and frames.npz"
    if case == "unknown file":
        (ep / "notes.txt").write_text("hello")
        return "unknown files ['notes.txt']"
    if case == "broken video":
        (src / "ep000" / "frames.mp4").write_bytes(b"not a video")
        return f"{src / 'ep000' / 'frames.mp4'}: not a readable video"
    if case == "states in some episodes":
        (ep / "states.npy").unlink()
        return f"{ep}: no states, while other episodes have one"
    if case == "action size":
        np.savetxt(ep / "actions.csv", np.zeros((T, A + 1)), delimiter=",")
        return "action size 3"
    if case == "episode lengths":
        np.savetxt(ep / "actions.csv", np.zeros((T - 1, A)), delimiter=",")
        np.save(ep / "states.npy", np.zeros((T, 3), np.float32))
        np.save(ep / "true_pos.npy", np.zeros((T, 1, 3)))
        shutil.rmtree(ep / "frames")
        np.savez(ep / "frames.npz", frames=frames(np.random.default_rng(0), n=T))
        return "episode length (actions) 3"
    if case == "true_pos shape":
        np.save(ep / "true_pos.npy", np.zeros((T + 1, 1, 4)))
        return f"{ep / 'true_pos.npy'}: must be numeric [frames, K, 2 or 3]"
    if case == "meta field":
        (src / "meta.json").write_text(json.dumps({"fps": 10}))
        return "meta.json: unknown fields ['fps']"
    if case == "action outside meta bounds":
        (src / "meta.json").write_text(json.dumps({"action_low": [-0.1, -0.1], "action_high": [0.1, 0.1]}))
        return "outside meta.json's [-0.1, 0.1]"
    if case == "float frames":
        shutil.rmtree(src / "ep002")
        (src / "ep002").mkdir()
        np.savez(src / "ep002" / "frames.npz", frames=np.zeros((T + 1, 32, 48, 3), np.float32))
        np.savetxt(src / "ep002" / "actions.csv", np.zeros((T, A)), delimiter=",")
        return f"{src / 'ep002' / 'frames.npz'}: frames must be uint8"
    raise AssertionError(case)


CASES = [
    "frame count", "image size", "size within an episode", "non-finite action", "no actions",
    "two frame sources", "unknown file", "broken video", "states in some episodes", "action size",
    "episode lengths", "true_pos shape", "meta field", "action outside meta bounds", "float frames",
]  # fmt: skip


@pytest.mark.parametrize("case", CASES)
def test_bad_folder_is_refused_naming_the_file(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = recorded(tmp_path / "src")
    expected = _break(src, case)
    out = tmp_path / "ds"
    assert main([str(src), "--out", str(out), "--size", "24"]) == 2
    err = capsys.readouterr().err
    assert expected in err, err
    assert "Traceback" not in err and len(err) < 600
    assert not out.exists() and not list(tmp_path.glob(".ds.*"))  # nothing half-written


def test_an_existing_dataset_survives_a_bad_import(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = recorded(tmp_path / "src")
    out = tmp_path / "ds"
    assert main([str(src), "--out", str(out), "--size", "24"]) == 0
    before = (out / "dataset.json").read_text()
    assert main([str(src), "--out", str(out), "--size", "24"]) == 2
    assert "not empty (pass --overwrite" in capsys.readouterr().err
    _break(src, "non-finite action")
    assert main([str(src), "--out", str(out), "--size", "24", "--overwrite"]) == 2
    assert (out / "dataset.json").read_text() == before
    assert main([str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 2
    assert "no such folder" in capsys.readouterr().err
    for flags, message in (
        (["--length", "0"], "--length must be >= 1, got 0"),
        (["--size", "8"], "--size must be in [16, 128], got 8"),
    ):
        assert main([str(src), "--out", str(tmp_path / "y"), *flags]) == 2
        assert message in capsys.readouterr().err
    # --overwrite replaces a dataset, never another folder (checked before any episode is read).
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "keep.txt").write_text("precious")
    assert main([str(src), "--out", str(notes), "--size", "24", "--overwrite"]) == 2
    assert "not a dataset folder" in capsys.readouterr().err
    assert [p.name for p in notes.iterdir()] == ["keep.txt"]
