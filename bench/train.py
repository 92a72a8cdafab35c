"""DPN training-step time against its floor: one encoder forward + backward on the same frames.

    .venv/bin/python bench/train.py [--preset cpu] [--size 48] [--threads 1] [--repeats 20]

Prints a Markdown table: per step, the encoder alone (2B frames forward + backward, the least any
method on these frames can cost), the full DPN step at several planner lengths n_p, and the
overhead of the planner's second-order differentiation over that floor.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

# Run as `python bench/train.py`, this folder comes first on sys.path and its sim.py would shadow
# the `sim` package; drop it before importing anything that imports sim.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import torch  # noqa: E402

from trainer.config import PRESETS  # noqa: E402
from trainer.dpn import DPN  # noqa: E402
from trainer.methods import Batch  # noqa: E402


def median_times(fns: dict[str, Callable[[], None]], repeats: int) -> dict[str, float]:
    """Median seconds per call; the candidates take turns so background load hits them alike."""
    for fn in fns.values():
        fn()  # warm-up: allocator and kernels
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            started = time.perf_counter()
            fn()
            samples[name].append(time.perf_counter() - started)
    return {name: statistics.median(values) for name, values in samples.items()}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    parser.add_argument("--size", type=int, default=48)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=20)
    # n_p = 0 with the zero start never reaches the encoder (no gradient flows back to it): not a floor.
    parser.add_argument("--plan-steps", type=int, nargs="+", default=[1, 5, 10, 20])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    base = PRESETS[args.preset]
    config = dataclasses.replace(base, encoder=dataclasses.replace(base.encoder, image_size=args.size))
    b, h = config.batch_size, config.horizon
    gen = torch.Generator().manual_seed(0)
    batch = Batch(
        obs_start=torch.randint(0, 256, (b, args.size, args.size, 3), dtype=torch.uint8, generator=gen),
        actions=torch.rand(b, h, 2, generator=gen) * 2 - 1,
        obs_end=torch.randint(0, 256, (b, args.size, args.size, 3), dtype=torch.uint8, generator=gen),
        state_start=torch.zeros(b, 4),
        state_end=torch.zeros(b, 4),
    )
    encoder_model = DPN(config, 2, h)

    def encoder_only() -> None:
        encoder_model.zero_grad(set_to_none=True)
        encoder_model.encoder(torch.cat((batch.obs_start, batch.obs_end))).square().sum().backward()

    fns: dict[str, Callable[[], None]] = {"encoder fwd+bwd (floor)": encoder_only}
    for n_p in args.plan_steps:
        model = DPN(dataclasses.replace(config, n_plan_steps=n_p), 2, h)

        def step(model: DPN = model) -> None:
            model.zero_grad(set_to_none=True)
            model.loss(batch)[0].backward()

        fns[f"DPN step, n_p = {n_p}"] = step
    times = median_times(fns, args.repeats)
    floor = times["encoder fwd+bwd (floor)"]
    print(
        f"preset {args.preset}, {args.size}x{args.size} frames, batch {b}, H {h}, "
        f"{args.threads} thread(s), torch {torch.__version__}, {platform.processor() or platform.machine()}\n"
    )
    print("| what | ms / step | x floor |\n|---|---:|---:|")
    for what, seconds in times.items():
        print(f"| {what} | {seconds * 1e3:.1f} | {seconds / floor:.2f} |")


if __name__ == "__main__":
    main()
