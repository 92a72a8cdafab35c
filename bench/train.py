"""DPN training-step time against its floor: one encoder forward + backward on the same frames.

    .venv/bin/python bench/train.py [--preset cpu] [--size 48] [--threads 1] [--repeats 30]
        [--plan-steps 1 5 10 20] [--autograd]

Prints a Markdown table: per step, the encoder alone (2B frames forward + backward, the least any
method on these frames can cost), the full DPN step at several planner lengths n_p (with
`--autograd` also the step with the planner's gradients from autograd.grad, `DPN.plan_autograd`),
and the overhead over that floor.

Built for a shared, loaded machine: the candidates take turns within each round (the order
reversed every other round, so none always runs right after the same neighbour), each call is
timed in wall-clock and in process CPU time (which time slices lost to other processes do not
inflate), and the ratio to the floor is taken per round, against the floor timed in that same
round, then the median over rounds; the spread is the interquartile range of those ratios.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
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

from trainer.config import PRESETS, TrainConfig  # noqa: E402
from trainer.dpn import DPN  # noqa: E402
from trainer.methods import Batch  # noqa: E402

FLOOR = "encoder fwd+bwd (floor)"
Sample = tuple[float, float]  # wall seconds, CPU seconds


def interleaved(fns: dict[str, Callable[[], None]], repeats: int) -> dict[str, list[Sample]]:
    """`repeats` rounds of one call each, the candidates taking turns so background load hits them alike."""
    for fn in fns.values():
        fn()  # warm-up: allocator and kernels
        fn()
    samples: dict[str, list[Sample]] = {name: [] for name in fns}
    names = list(fns)
    for round_ in range(repeats):
        for name in names if round_ % 2 == 0 else names[::-1]:
            wall, cpu = time.perf_counter(), time.process_time()
            fns[name]()
            samples[name].append((time.perf_counter() - wall, time.process_time() - cpu))
    return samples


def ratio_stats(samples: list[Sample], floor: list[Sample], which: int) -> tuple[float, float, float]:
    """Median and quartiles over rounds of this candidate's time / the floor's in the same round."""
    ratios = [s[which] / f[which] for s, f in zip(samples, floor, strict=True)]
    q1, median, q3 = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else (ratios[0],) * 3
    return median, q1, q3


def synthetic_batch(config: TrainConfig, size: int) -> Batch:
    b, h = config.batch_size, config.horizon
    gen = torch.Generator().manual_seed(0)
    return Batch(
        obs_start=torch.randint(0, 256, (b, size, size, 3), dtype=torch.uint8, generator=gen),
        actions=torch.rand(b, h, 2, generator=gen) * 2 - 1,
        obs_end=torch.randint(0, 256, (b, size, size, 3), dtype=torch.uint8, generator=gen),
        state_start=torch.rand(b, config.state_dim, generator=gen),
        state_end=torch.rand(b, config.state_dim, generator=gen),
    )


def candidates(
    config: TrainConfig, batch: Batch, plan_steps: list[int], autograd: bool
) -> dict[str, Callable[[], None]]:
    h = config.horizon
    floor_model = DPN(config, 2, h)

    def encoder_only() -> None:
        floor_model.zero_grad(set_to_none=True)
        floor_model.encoder(torch.cat((batch.obs_start, batch.obs_end))).square().sum().backward()

    fns: dict[str, Callable[[], None]] = {FLOOR: encoder_only}
    for n_p in plan_steps:
        for use_autograd in (False, True) if autograd else (False,):
            torch.manual_seed(0)  # both planners on the same weights
            model = DPN(dataclasses.replace(config, n_plan_steps=n_p), 2, h)
            model.autograd_planner = use_autograd

            def step(model: DPN = model) -> None:
                model.zero_grad(set_to_none=True)
                model.loss(batch)[0].backward()

            fns[f"DPN step, n_p = {n_p}{' (autograd planner)' if use_autograd else ''}"] = step
    return fns


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    parser.add_argument("--size", type=int, default=48)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=30, help="rounds (each candidate once per round)")
    # n_p = 0 with the zero start never reaches the encoder (no gradient flows back to it): not a floor.
    parser.add_argument("--plan-steps", type=int, nargs="+", default=[1, 5, 10, 20])
    parser.add_argument("--autograd", action="store_true", help="also time DPN.plan_autograd (the reference)")
    args = parser.parse_args()
    if args.repeats < 1 or args.threads < 1:
        parser.error("--repeats and --threads must be >= 1")
    torch.set_num_threads(args.threads)
    base = PRESETS[args.preset]
    config = dataclasses.replace(
        base, encoder=dataclasses.replace(base.encoder, image_size=args.size), state_dim=4
    )
    batch = synthetic_batch(config, args.size)
    fns = candidates(config, batch, args.plan_steps, args.autograd)
    load_before = os.getloadavg()
    samples = interleaved(fns, args.repeats)
    load_after = os.getloadavg()
    print(
        f"preset {args.preset}, {args.size}x{args.size} frames, batch {config.batch_size}, "
        f"H {config.horizon}, {args.threads} thread(s), {args.repeats} rounds, torch {torch.__version__}, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"load average {load_before[0]:.2f} -> {load_after[0]:.2f}\n"
    )
    print("| what | wall ms | x floor (IQR) | CPU ms | x floor (IQR) |\n|---|---:|---:|---:|---:|")
    for what, values in samples.items():
        wall = statistics.median(s[0] for s in values) * 1e3
        cpu = statistics.median(s[1] for s in values) * 1e3
        cells = []
        for which in (0, 1):
            median, q1, q3 = ratio_stats(values, samples[FLOOR], which)
            cells.append(f"{median:.2f} ({q1:.2f}-{q3:.2f})")
        print(f"| {what} | {wall:.1f} | {cells[0]} | {cpu:.1f} | {cells[1]} |")


if __name__ == "__main__":
    main()
