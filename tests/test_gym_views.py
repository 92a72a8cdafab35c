"""`dpn collect --env gym:<id> --views`: several free cameras tiled into one frame, and its bad options."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sim.collect import main
from sim.dataset import Dataset
from sim.gym_views import grid, parse_views

TOP = {"distance": 1.6, "elevation": -90, "azimuth": 90, "lookat": [0.2, -0.3, -0.3]}
SIDE = {"distance": 1.5, "elevation": -15, "azimuth": 90, "lookat": [0.3, -0.3, -0.1]}
BASE = ["--env", "gym:Pusher-v5", "--episodes", "2", "--length", "3", "--size", "32"]


def _collect(out: Path, views: list[dict[str, object]], *extra: str) -> Dataset:
    assert main([*BASE, "--out", str(out), "--views", json.dumps(views), *extra]) == 0
    return Dataset.open(out)


def _frames(data: Dataset) -> np.ndarray:
    return data.load()["images"]


def test_each_view_is_one_tile_in_the_order_given(tmp_path: Path) -> None:
    forward = _frames(_collect(tmp_path / "ab", [TOP, SIDE]))
    backward = _frames(_collect(tmp_path / "ba", [SIDE, TOP]))
    assert forward.shape[-3:] == (32, 32, 3)
    left, right = forward[..., :, :16, :], forward[..., :, 16:, :]
    # The same episodes (same seed): swapping the views swaps the tiles, pixel for pixel.
    np.testing.assert_array_equal(left, backward[..., :, 16:, :])
    np.testing.assert_array_equal(right, backward[..., :, :16, :])
    assert not np.array_equal(left, right)  # two cameras, two pictures
    assert left[:, 1:].std(axis=(0, 1)).max() > 0  # and the arm moves in them


def test_views_from_a_json_file_are_the_same_cameras(tmp_path: Path) -> None:
    inline = _collect(tmp_path / "inline", [TOP, SIDE])
    file = tmp_path / "views.json"
    file.write_text(json.dumps([TOP, SIDE], indent=2))
    assert main([*BASE, "--out", str(tmp_path / "file"), "--views", str(file)]) == 0
    from_file = Dataset.open(tmp_path / "file")
    assert from_file.manifest["views"] == inline.manifest["views"]  # the manifest holds the cameras
    np.testing.assert_array_equal(_frames(from_file), _frames(inline))


def test_a_grid_cell_without_a_view_stays_black_and_the_manifest_records_the_views(tmp_path: Path) -> None:
    data = _collect(tmp_path / "three", [TOP, SIDE, TOP])
    frames = _frames(data)
    assert frames[..., 16:, 16:, :].max() == 0  # 3 views in 2 x 2: the last tile is empty
    assert frames[..., 16:, :16, :].max() > 0
    np.testing.assert_array_equal(frames[..., :16, :16, :], frames[..., 16:, :16, :])  # TOP twice
    meta = data.manifest
    assert [v["azimuth"] for v in meta["views"]] == [90.0, 90.0, 90.0]
    assert [v["elevation"] for v in meta["views"]] == [-90.0, -15.0, -90.0]
    assert meta["resize"] is None and meta["rendered_size"] == [32, 32]


def test_grid_is_the_squarest_that_holds_the_views() -> None:
    shapes = [(1, 1), (1, 2), (2, 2), (2, 2), (2, 3), (2, 3), (3, 3), (3, 3), (3, 3)]
    assert [grid(n) for n in range(1, 10)] == shapes
    assert parse_views(json.dumps([TOP]))[0].lookat == (0.2, -0.3, -0.3)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--views", "{not json"], "--views: not valid JSON"),
        (["--views", "[]"], "--views: must be a JSON list of 1 to 9"),
        (["--views", json.dumps([TOP] * 10)], "--views: must be a JSON list of 1 to 9"),
        (["--views", "[1]"], "--views: view 0: must be an object"),
        (["--views", json.dumps([TOP, {**TOP, "fovy": 45}])], "--views: view 1: unknown field 'fovy'"),
        (
            ["--views", json.dumps([{k: v for k, v in TOP.items() if k != "azimuth"}])],
            "missing field 'azimuth'",
        ),
        (["--views", json.dumps([{**TOP, "distance": 0}])], "distance must be > 0"),
        (["--views", json.dumps([{**TOP, "elevation": "up"}])], "elevation must be a finite number"),
        (["--views", json.dumps([{**TOP, "lookat": [0, 1]}])], "lookat must be a list of 3 finite numbers"),
        (["--views", json.dumps([TOP, SIDE, TOP]), "--size", "33"], "--size 33: 3 views tile as 2 x 2"),
        (["--views", json.dumps([TOP]), "--camera", "-1"], "give --views or --camera, not both"),
        (["--views", "/no/such/views.json"], "--views /no/such/views.json: cannot be read (No such file"),
        (["--env", "reacher", "--views", json.dumps([TOP])], "--views: only for --env gym:<id>"),
    ],
)
def test_bad_views(args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bad"
    assert main([*BASE, "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.splitlines()[-1]) < 600
    assert not out.exists()
