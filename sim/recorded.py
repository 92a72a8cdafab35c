"""Reading one recorded episode folder for `dpn import` (the layout is in docs/data.md).

Each reader checks what it can see in its own file (dtype, rank, finiteness) and raises RecordingError
naming the file; what needs several files or episodes (frame count = actions + 1, one image size,
one action size) is checked by `sim.importer`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from sim.gym_env import to_square

VIDEO = "frames.mp4"
PNG_DIR = "frames"
NPZ = "frames.npz"
ACTIONS = ("actions.npy", "actions.csv")
STATES = ("states.npy", "states.csv")
TRUE_POS = "true_pos.npy"
KNOWN = {VIDEO, PNG_DIR, NPZ, *ACTIONS, *STATES, TRUE_POS}


class RecordingError(ValueError):
    """A recorded episode or folder `dpn import` cannot use; the message names the file and the fault."""


@dataclass(frozen=True)
class Recorded:
    """One episode as read from disk, before any cross-episode check."""

    name: str
    frames: np.ndarray  # uint8 [N, S, S, 3], already resized: a long recording never sits in memory whole
    image_hw: tuple[int, int]  # the recorded frames' size
    frames_file: Path
    actions: np.ndarray  # float64 [T, A]
    actions_file: Path
    states: np.ndarray | None  # float32 [N, D]
    true_pos: np.ndarray | None  # float32 [N, K, 2|3]


def _rgb(array: np.ndarray, path: Path) -> np.ndarray:
    if array.dtype != np.uint8:
        raise RecordingError(f"{path}: frames must be uint8, got {array.dtype}")
    if array.ndim == 3:  # grayscale frames [N, H, W]
        array = np.repeat(array[..., None], 3, axis=-1)
    if array.ndim != 4 or array.shape[-1] not in (3, 4):
        raise RecordingError(f"{path}: frames must be [N, H, W, 3] (RGB), got shape {array.shape}")
    return np.ascontiguousarray(array[..., :3])


def read_video(path: Path) -> np.ndarray:
    import imageio.v3 as iio  # imageio's FFMPEG plugin, with the ffmpeg binary of imageio-ffmpeg

    try:
        frames = iio.imread(path, plugin="FFMPEG")
    except (OSError, RuntimeError, ValueError, StopIteration) as exc:
        raise RecordingError(f"{path}: not a readable video ({str(exc).splitlines()[0][:200]})") from None
    return _rgb(np.asarray(frames), path)


def read_pngs(folder: Path) -> np.ndarray:
    files = sorted(folder.glob("*.png"))
    others = sorted(p.name for p in folder.iterdir() if p.suffix.lower() != ".png")
    if others:
        raise RecordingError(f"{folder}: holds files other than .png frames: {others[:5]}")
    if not files:
        raise RecordingError(f"{folder}: no .png frames")
    frames = []
    for file in files:
        try:
            with Image.open(file) as image:
                frames.append(np.asarray(image.convert("RGB"), dtype=np.uint8))
        except (OSError, UnidentifiedImageError) as exc:
            raise RecordingError(f"{file}: not a readable PNG ({exc})") from None
        if frames[-1].shape != frames[0].shape:
            raise RecordingError(
                f"{file}: frame is {frames[-1].shape[1]}x{frames[-1].shape[0]}, "
                f"{files[0].name} is {frames[0].shape[1]}x{frames[0].shape[0]}: one image size per episode"
            )
    return np.stack(frames)


def read_npz_frames(path: Path) -> np.ndarray:
    try:
        with np.load(path, allow_pickle=False) as npz:
            names = list(npz.files)
            if len(names) != 1:
                raise RecordingError(f"{path}: must hold exactly one array (the frames), holds {names[:5]}")
            frames = npz[names[0]]
    except (OSError, ValueError, EOFError) as exc:
        if isinstance(exc, RecordingError):
            raise
        raise RecordingError(f"{path}: not a readable .npz ({exc})") from None
    return _rgb(frames, path)


def read_table(path: Path) -> np.ndarray:
    """A 2-D float array from .npy or .csv (comma-separated; one header row allowed), all finite."""
    try:
        if path.suffix == ".npy":
            array = np.load(path, allow_pickle=False)
        else:
            try:
                array = np.loadtxt(path, delimiter=",", ndmin=2, dtype=np.float64)
            except ValueError:
                array = np.loadtxt(path, delimiter=",", ndmin=2, dtype=np.float64, skiprows=1)
    except (OSError, ValueError, EOFError) as exc:
        raise RecordingError(f"{path}: not a readable numeric table ({str(exc)[:200]})") from None
    if array.dtype.kind not in "fiu":
        raise RecordingError(f"{path}: must be numeric, got dtype {array.dtype}")
    if array.ndim == 1:  # one value per step
        array = array[:, None]
    if array.ndim != 2 or array.shape[1] < 1:
        raise RecordingError(f"{path}: must be [steps, dims], got shape {array.shape}")
    if not np.isfinite(array).all():
        row = int(np.flatnonzero(~np.isfinite(array).all(axis=1))[0])
        raise RecordingError(f"{path}: row {row} holds a non-finite value (NaN or inf)")
    return array.astype(np.float64)


def _one(folder: Path, names: tuple[str, ...], what: str, required: bool) -> Path | None:
    found = [folder / n for n in names if (folder / n).exists()]
    if len(found) > 1:
        raise RecordingError(f"{folder}: has {' and '.join(p.name for p in found)}; give the {what} once")
    if not found and required:
        raise RecordingError(f"{folder}: no {what} ({' or '.join(names)})")
    return found[0] if found else None


def read_episode(folder: Path, size: int) -> Recorded:
    """The episode in `folder`: its frames (resized to `size`), actions and, if recorded, states and
    true positions."""
    unknown = sorted(p.name for p in folder.iterdir() if p.name not in KNOWN and not p.name.startswith("."))
    if unknown:
        raise RecordingError(f"{folder}: unknown files {unknown[:5]} (expected {sorted(KNOWN)})")
    frames_file = _one(folder, (VIDEO, PNG_DIR, NPZ), "frames", required=True)
    assert frames_file is not None
    if frames_file.name == VIDEO:
        frames = read_video(frames_file)
    elif frames_file.name == PNG_DIR:
        if not frames_file.is_dir():
            raise RecordingError(f"{frames_file}: must be a folder of .png frames")
        frames = read_pngs(frames_file)
    else:
        frames = read_npz_frames(frames_file)
    actions_file = _one(folder, ACTIONS, "actions", required=True)
    assert actions_file is not None
    actions = read_table(actions_file)
    if len(frames) != len(actions) + 1:
        raise RecordingError(
            f"{frames_file}: {len(frames)} frames for {len(actions)} actions in {actions_file.name}; "
            "an episode needs exactly actions + 1 frames"
        )
    states_file = _one(folder, STATES, "states", required=False)
    states = None
    if states_file is not None:
        states = read_table(states_file).astype(np.float32)
        if len(states) != len(frames):
            raise RecordingError(
                f"{states_file}: {len(states)} rows for {len(frames)} frames; one state per frame"
            )
    true_pos = None
    if (folder / TRUE_POS).exists():
        true_pos = _read_true_pos(folder / TRUE_POS, len(frames))
    image_hw = (int(frames.shape[1]), int(frames.shape[2]))
    resized = np.stack([to_square(frame, size) for frame in frames])
    return Recorded(folder.name, resized, image_hw, frames_file, actions, actions_file, states, true_pos)


def _read_true_pos(path: Path, n_frames: int) -> np.ndarray:
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise RecordingError(f"{path}: not a readable .npy ({str(exc)[:200]})") from None
    if array.dtype.kind not in "fiu" or array.ndim != 3 or array.shape[-1] not in (2, 3):
        raise RecordingError(f"{path}: must be numeric [frames, K, 2 or 3], got {array.dtype} {array.shape}")
    if len(array) != n_frames:
        raise RecordingError(f"{path}: {len(array)} rows for {n_frames} frames; one set of points per frame")
    if not np.isfinite(array).all():
        raise RecordingError(f"{path}: holds a non-finite value (NaN or inf)")
    return array.astype(np.float32)
