"""Benchmark of one dpn/Reacher-v0 process: rendered frames/s and physics steps/s.

    python bench/sim.py [--sizes 64 100] [--seconds 1.0] [--json PATH] [--no-pin]

Rows: render only (same state, one frame each), step only (one env step = 10 physics substeps),
step+render (what an image-based RL loop pays) and a collection episode loop (step, render,
state and positions, as `dpn collect` does). By default the process is pinned to one core, so
the numbers are per core; MuJoCo is the only work here (no torch).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

# Run as `python bench/sim.py`, this file's folder comes first on sys.path and would shadow the
# `sim` package with this very module; drop it before importing the package.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402

from sim.collect import ENVS, collect_episode  # noqa: E402
from sim.reacher import ReacherEnv  # noqa: E402


def _rate(fn: Callable[[], int], seconds: float) -> float:
    """Best-of-3 rate (units/s) of `fn`, which does some work and returns how many units it did."""
    fn()  # warm-up: GL context, caches
    best = 0.0
    for _ in range(3):
        done, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < seconds / 3:
            done += fn()
        best = max(best, done / elapsed)
    return best


def bench_size(size: int, seconds: float) -> list[dict[str, object]]:
    env = ReacherEnv(image_size=size)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(100, 2)).astype(np.float32)

    def render_only() -> int:
        for _ in range(100):
            env.render()
        return 100

    def step_only() -> int:
        for a in actions:
            env.step(a)
        return 100

    def step_render() -> int:
        for a in actions:
            env.step(a)
            env.render()
        return 100

    episode = iter(range(10**9))

    def collect_loop() -> int:  # counts frames: T+1 per episode of T=10
        for _ in range(10):
            collect_episode(env, seed=0, index=next(episode), length=10)
        return 110

    rows = [
        ("render only", render_only, "frames/s"),
        ("step only", step_only, "steps/s"),
        ("step+render", step_render, "steps/s"),
        ("collect episode loop", collect_loop, "frames/s"),
    ]
    results: list[dict[str, object]] = []
    for name, fn, unit in rows:
        rate = _rate(fn, seconds)
        results.append({"size": size, "case": name, "rate": rate, "unit": unit, "ms_per_item": 1e3 / rate})
    env.close()
    return results


def _gl_renderer() -> str:
    try:
        from OpenGL import GL

        env = ReacherEnv(image_size=16)
        env.render()  # makes a context current
        name = GL.glGetString(GL.GL_RENDERER)
        env.close()
        return name.decode() if isinstance(name, bytes) else str(name)
    except Exception as exc:  # informational only
        return f"unknown ({type(exc).__name__})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench/sim.py", description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 100], help="image sizes to measure")
    parser.add_argument("--seconds", type=float, default=1.5, help="time per row (best of 3 thirds)")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows to this JSON file")
    parser.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU core")
    args = parser.parse_args(argv)

    pinned = None
    if not args.no_pin and hasattr(os, "sched_setaffinity"):
        pinned = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {pinned})
    gl = _gl_renderer()
    rows = [row for size in args.sizes for row in bench_size(size, args.seconds)]

    print(
        f"dpn/Reacher-v0, MUJOCO_GL={os.environ.get('MUJOCO_GL')}, GL renderer: {gl}, pinned core: {pinned}"
    )
    print(f"{'size':>5}  {'case':<22} {'rate':>10}  {'unit':<9} {'ms each':>8}")
    for row in rows:
        print(
            f"{row['size']:>5}  {row['case']:<22} {row['rate']:>10.0f}  {row['unit']:<9} {row['ms_per_item']:>8.3f}"
        )
    if args.json is not None:
        report = {
            "env": ENVS["reacher"][0],
            "mujoco_gl": os.environ.get("MUJOCO_GL"),
            "gl_renderer": gl,
            "pinned_core": pinned,
            "python": platform.python_version(),
            "machine": platform.machine(),
            "rows": rows,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
