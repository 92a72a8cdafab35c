"""Benchmark of the dpn envs (reacher, pusher, rope) in one process: rendered frames/s and steps/s.

    python bench/sim_speed.py [--envs reacher pusher rope] [--sizes 64 100] [--seconds 1.0] [--json PATH] [--no-pin]

Rows per env and size: render only (same state, one frame each), step only (one env step = the env's
frame_skip physics substeps: reacher 10, pusher 20, rope 100; the physics column counts those),
step+render (what an image-based RL loop pays) and a collection episode loop (step, render, state
and positions, as `dpn collect` does, with the env's default episode length). By default the
process is pinned to one core, so the numbers are per core; MuJoCo is the only work here (no torch).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

from sim.collect import DEFAULTS, ENVS, collect_episode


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


def _make(name: str, size: int) -> Any:
    env_id, kwargs = ENVS[name]
    return gymnasium.make(env_id, disable_env_checker=True, **kwargs, image_size=size).unwrapped


def bench_size(name: str, size: int, seconds: float) -> list[dict[str, object]]:
    env = _make(name, size)
    env.reset(seed=0)
    length = DEFAULTS[name].length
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

    def collect_loop() -> int:  # counts frames: T+1 per episode
        for _ in range(4):
            collect_episode(env, seed=0, index=next(episode), length=length)
        return 4 * (length + 1)

    rows = [
        ("render only", render_only, "frames/s"),
        ("step only", step_only, "steps/s"),
        ("step+render", step_render, "steps/s"),
        ("collect episode loop", collect_loop, "frames/s"),
    ]
    results: list[dict[str, object]] = []
    for case, fn, unit in rows:
        rate = _rate(fn, seconds)
        physics = rate * env.frame_skip if unit == "steps/s" else None
        results.append(
            {
                "env": name,
                "size": size,
                "case": case,
                "rate": rate,
                "unit": unit,
                "ms_per_item": 1e3 / rate,
                "physics_steps_per_s": physics,
            }
        )
    env.close()
    return results


def _gl_renderer() -> str:
    try:
        from OpenGL import GL

        env = _make("reacher", 16)
        env.render()  # makes a context current
        name = GL.glGetString(GL.GL_RENDERER)
        env.close()
        return name.decode() if isinstance(name, bytes) else str(name)
    except Exception as exc:  # informational only
        return f"unknown ({type(exc).__name__})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench/sim_speed.py", description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", choices=sorted(ENVS), default=list(ENVS), help="envs to measure")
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
    rows = [row for name in args.envs for size in args.sizes for row in bench_size(name, size, args.seconds)]

    print(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}, GL renderer: {gl}, pinned core: {pinned}")
    print(
        f"{'env':<8} {'size':>5}  {'case':<22} {'rate':>10}  {'unit':<9} {'ms each':>8} {'physics steps/s':>16}"
    )
    for row in rows:
        physics = "" if row["physics_steps_per_s"] is None else f"{row['physics_steps_per_s']:.0f}"
        print(
            f"{row['env']:<8} {row['size']:>5}  {row['case']:<22} {row['rate']:>10.0f}  {row['unit']:<9} "
            f"{row['ms_per_item']:>8.3f} {physics:>16}"
        )
    if args.json is not None:
        report = {
            "envs": {name: ENVS[name][0] for name in args.envs},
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
