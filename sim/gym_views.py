"""Several camera views of a MuJoCo gym env tiled into one square frame (`dpn collect --views`).

One camera rarely sees every joint of an arm: from above, a joint that lifts the arm moves it along
the line of sight; from the side, the shoulder's pan does. `--views` takes free cameras (MuJoCo's
`distance`, `elevation`, `azimuth`, `lookat`, as in gymnasium's `default_camera_config`) and renders
each into one tile of a grid that fills the `--size` square, so that the dataset, the encoder and the
service still see one RGB frame (docs/data.md, "Several views in one frame").
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

MAX_VIEWS = 9
FIELDS = ("distance", "elevation", "azimuth", "lookat")


@dataclass(frozen=True)
class FreeView:
    """A MuJoCo free camera: it looks at `lookat` from `distance` metres, at these angles (degrees)."""

    distance: float
    elevation: float
    azimuth: float
    lookat: tuple[float, float, float]


def _finite_number(value: Any) -> bool:
    """A JSON number that is finite (JSON's true and false are not numbers here)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _view(item: Any, index: int) -> FreeView:
    where = f"--views: view {index}"
    if not isinstance(item, dict):
        raise ValueError(f"{where}: must be an object with {', '.join(FIELDS)}")
    unknown = sorted(set(item) - set(FIELDS))
    missing = [f for f in FIELDS if f not in item]
    if unknown or missing:
        what = f"unknown field {unknown[0][:50]!r}" if unknown else f"missing field {missing[0]!r}"
        raise ValueError(f"{where}: {what} (fields: {', '.join(FIELDS)})")
    numbers = {}
    for name in ("distance", "elevation", "azimuth"):
        if not _finite_number(item[name]):
            raise ValueError(f"{where}: {name} must be a finite number")
        numbers[name] = float(item[name])
    if not numbers["distance"] > 0:
        raise ValueError(f"{where}: distance must be > 0, got {numbers['distance']}")
    lookat = item["lookat"]
    if not isinstance(lookat, list) or len(lookat) != 3 or not all(map(_finite_number, lookat)):
        raise ValueError(f"{where}: lookat must be a list of 3 finite numbers")
    lookat_xyz = (float(lookat[0]), float(lookat[1]), float(lookat[2]))
    return FreeView(numbers["distance"], numbers["elevation"], numbers["azimuth"], lookat_xyz)


def parse_views(text: str) -> tuple[FreeView, ...]:
    """`--views` (a JSON list of free cameras, or a .json file holding one) as FreeViews; a ValueError
    naming the flag otherwise."""
    if text.strip().endswith(".json") and not text.lstrip().startswith("["):
        path = Path(text.strip())
        try:
            text = path.read_text()
        except OSError as exc:
            raise ValueError(f"--views {str(path)[:200]}: cannot be read ({exc.strerror})") from None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--views: not valid JSON ({exc.msg} at character {exc.pos})") from None
    if not isinstance(value, list) or not 1 <= len(value) <= MAX_VIEWS:
        raise ValueError(f"--views: must be a JSON list of 1 to {MAX_VIEWS} camera objects")
    return tuple(_view(item, i) for i, item in enumerate(value))


def views_json(views: tuple[FreeView, ...]) -> str:
    """Canonical JSON of `views` (what GymSpec and the manifest hold)."""
    return json.dumps([{**asdict(v), "lookat": list(v.lookat)} for v in views], sort_keys=True)


def grid(count: int) -> tuple[int, int]:
    """(rows, columns) of the tiles: the squarest grid that holds `count` views, filled row by row."""
    cols = math.ceil(math.sqrt(count))
    return math.ceil(count / cols), cols


def check_tiling(count: int, size: int) -> None:
    """Each tile must be a whole number of pixels: `size` divisible by the grid's rows and columns."""
    rows, cols = grid(count)
    for n, what in ((rows, "rows"), (cols, "columns")):
        if size % n:
            raise ValueError(
                f"--size {size}: {count} views tile as {rows} x {cols}; the size must divide by the {n} {what}"
            )


class TiledViews(gymnasium.Wrapper[Any, Any, Any, Any]):
    """render() as the views of `env.unwrapped`'s MuJoCo model, tiled into a [size, size, 3] frame.

    Rendered with our own `mujoco.Renderer` (shadows off, as our envs render) instead of gymnasium's
    single camera; a tile left over in the grid (3 views in 2 x 2) stays black.
    """

    def __init__(self, env: gymnasium.Env[Any, Any], size: int, views: tuple[FreeView, ...]) -> None:
        super().__init__(env)
        model: Any = getattr(env.unwrapped, "model", None)
        if not hasattr(model, "ncam") or not hasattr(env.unwrapped, "data"):
            raise ValueError("--views: needs a MuJoCo env (one with .model and .data), this one has none")
        check_tiling(len(views), size)
        import mujoco

        rows, self.cols = grid(len(views))
        self.size, self.tile_h, self.tile_w = size, size // rows, size // self.cols
        # The offscreen buffer must hold a tile; the model's default (640 x 480) already does.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.tile_w)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.tile_h)
        self._renderer: Any = None
        self._cameras = []
        for view in views:
            camera = mujoco.MjvCamera()
            camera.type = mujoco.mjtCamera.mjCAMERA_FREE
            camera.distance, camera.elevation, camera.azimuth = view.distance, view.elevation, view.azimuth
            camera.lookat[:] = view.lookat
            self._cameras.append(camera)

    def render(self) -> np.ndarray:
        import mujoco

        unwrapped: Any = self.env.unwrapped
        if self._renderer is None:  # lazily: an env made only to step never opens a GL context
            self._renderer = mujoco.Renderer(unwrapped.model, self.tile_h, self.tile_w)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        frame = np.zeros((self.size, self.size, 3), dtype=np.uint8)
        for i, camera in enumerate(self._cameras):
            self._renderer.update_scene(unwrapped.data, camera=camera)
            row, col = divmod(i, self.cols)
            top, left = row * self.tile_h, col * self.tile_w
            frame[top : top + self.tile_h, left : left + self.tile_w] = self._renderer.render()
        return frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()
