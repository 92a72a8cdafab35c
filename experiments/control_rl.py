"""SAC on an untrained encoder's reward, or on any exported model's, under an experiment's frozen settings.

    python experiments/control_rl.py --like runs/rope --init 0 --out runs/control-rl/rope
    python experiments/control_rl.py --like runs/rope --model runs/models/dpnsteps-s0/1 --out runs/rl/dpnsteps

With `--model`, that version folder is served (as model NAME, its folder's parent's name) instead
of the control: a model trained outside an experiment, run under the experiment's settings.

The control is `dpn eval-metric`'s untrained row (trainer.rank_scores.control_model: the architecture
and Huber delta of the experiment's DPN model, weights drawn from `--init`), exported as model
`control` into OUT/models. Every SAC run of the experiment in `--like` (its tasks, seeds and
spec.json settings) is rerun against it, served by `dpn serve` on loopback exactly as
`dpn experiment` serves its models, by the experiment's own runner (`python -m dpn.experiment_run`);
finished runs (done.json) are skipped, so the script resumes. Prints the table of final true distances
beside the experiment's own rows. docs/results.md, "Which offline measure predicts RL", uses it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from dpn.experiment_plan import DONE, child_env
from dpn.experiment_service import register_goals, serve
from dpn.sac_run_spec import SacRunSpec
from metric.checkpoint import list_versions, load_version, save_version, version_path
from metric.digest import sha256_file
from trainer.rank_scores import control_model

MODEL = "control"


def export_control(like: Path, init: int, repo: Path) -> dict[str, object]:
    """The untrained encoder as `repo`/control/1 (kept if it exists); its served identity."""
    dpn = load_version(version_path(like / "models", "dpn", list_versions(like / "models", "dpn")[-1]))
    config = dpn.manifest.encoder_config()
    if not list_versions(repo, MODEL):
        model = control_model(config, init, dpn.manifest.huber_delta)
        save_version(
            repo,
            MODEL,
            model.encoder,
            config,
            method="control",
            steps_trained=0,
            huber_delta=dpn.manifest.huber_delta,
            dataset_fingerprint=dpn.manifest.dataset_fingerprint,
            training_config={"init_seed": init, "like": str(like)},
        )
    folder = version_path(repo, MODEL, 1)
    return {"version": 1, "weights_sha256": sha256_file(folder / "encoder.safetensors")}


def export_model(folder: Path, name: str, repo: Path) -> dict[str, object]:
    """A version folder copied in as `repo`/NAME/<its version> (kept if it exists); its served identity.

    The copy keeps the folder's version number: the service refuses a manifest whose version is not
    its folder's."""
    version = int(folder.name)
    target = version_path(repo, name, version)
    if not target.exists():
        load_version(folder)  # refuses a folder whose weights do not match its manifest
        shutil.copytree(folder, target)
    return {"version": version, "weights_sha256": sha256_file(target / "encoder.safetensors")}


def final_distance(folder: Path) -> float:
    return float(json.loads((folder / "result.json").read_text())["final_goal_distance"])


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--like", type=Path, required=True, help="a finished dpn experiment's --out folder")
    parser.add_argument("--init", type=int, default=0, help="seed of the untrained weights")
    parser.add_argument(
        "--model", type=Path, help="a version folder to serve instead of the untrained control"
    )
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()

    # The SAC runs of the experiment's first method: every method's runs share the settings.
    methods = sorted(p.name for p in (args.like / "runs").glob("*") if list(p.glob("task*/seed*/spec.json")))
    if not methods:
        print(f"--like: no SAC runs under {args.like}/runs", file=sys.stderr)
        return 2
    specs = sorted((args.like / "runs" / methods[0]).glob("task*/seed*/spec.json"))
    name = args.model.parent.name if args.model else MODEL
    if args.model:
        identity = export_model(args.model, name, args.out / "models")
    else:
        identity = export_control(args.like, args.init, args.out / "models")
    base = [SacRunSpec.read(p.parent) for p in specs]
    tasks = sorted({s.task for s in base})
    with serve(args.out / "models", args.out / "service", "zenoh", {name: identity}) as service:
        register_goals(service, base[0].env, tasks, sorted({s.image_size for s in base}))
        todo = []
        for spec in base:
            run = replace(
                spec,
                method=name,
                model=name,
                version=int(str(identity["version"])),
                weights_sha256=str(identity["weights_sha256"]),
                zenoh_connect=(str(service.zenoh_endpoint),),
            )
            folder = args.out / "runs" / name / f"task{spec.task}" / f"seed{spec.seed}"
            if run.is_done(folder):
                continue
            folder.mkdir(parents=True, exist_ok=True)
            run.write(folder)
            todo.append(folder)
        print(f"{len(todo)} of {len(base)} SAC runs to do, {args.jobs} at a time", flush=True)

        def one(folder: Path) -> int:
            with open(folder / "run.log", "ab") as log:
                command = [sys.executable, "-m", "dpn.experiment_run", str(folder)]
                code = subprocess.call(command, stdout=log, stderr=subprocess.STDOUT, env=child_env())
            print(f"{folder}: exit {code}", flush=True)
            return code

        with ThreadPoolExecutor(args.jobs) as pool:
            codes = list(pool.map(one, todo))
    if any(codes):
        return 1
    print("| reward | final true distance (m) | runs | per run (task, seed) |\n|---|---:|---:|---|")
    for method, root in (
        (name, args.out),
        *((m, args.like) for m in methods),
    ):
        folders = sorted((root / "runs" / method).glob(f"task*/seed*/{DONE}"))
        values = np.array([final_distance(f.parent) for f in folders])
        if len(values):
            runs = zip(folders, values, strict=True)
            cells = ", ".join(f"{f.parent.parent.name[4:]}/{f.parent.name[4:]}: {v:.4f}" for f, v in runs)
            sem = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else float("nan")
            print(f"| {method} | {values.mean():.4f} ± {sem:.4f} | {len(values)} | {cells} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
