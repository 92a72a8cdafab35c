"""`dpn experiment`: the paper's simulated comparison end to end, through our own service.

    dpn experiment --env reacher --methods dpn,inverse,vae,pixel --tasks 0,1,2 --seeds 0,1,2 \
        --preset cpu --rl-steps 20000 --transport zenoh --out runs/reacher-cpu

Stages, each visible with its progress and ETA, each skipped when its output is already there:
1. collect the random dataset (`dpn collect`), or reuse <out>/data/<env> if its manifest matches;
2. train one model per method (`dpn train`) into <out>/models, or reuse the latest version when its
   training config and dataset fingerprint match (an interrupted training resumes);
3. serve every model on loopback (`dpn serve`, free ports) and register each task's goal image;
4. run SAC per method x task x seed with rewards from the service over Zenoh or HTTP, plus the
   `oracle` row on the env's own reward, in parallel processes (the learned metrics' SAC reward is
   each model's served one, or the one `--reward-transform` asks the service for); a run
   with a matching done.json is not run again, so an interrupted experiment resumes where it stopped;
5. measure every metric along each final policy's rollout (through the service), and write
   results.md, results.json, distance_vs_steps.png and metric_along_trajectory.png.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import tyro

from dpn.experiment_defaults import env_defaults
from dpn.experiment_plan import (
    DONE,
    ORACLE,
    PROGRESS,
    SPEC,
    ExperimentConfig,
    Job,
    JobPool,
    Run,
    UsageError,
    dpn_command,
    last_csv_value,
    make_plan,
    planned_runs,
    read_progress,
    run_is_done,
    write_json,
)
from dpn.experiment_service import (
    Service,
    StageError,
    distances_current,
    measure_rollouts,
    register_goals,
    serve,
    tail,
)

# Training-config fields that say where a run lives, not what it learns: ignored when reusing a model.
LOCATION_FIELDS = {"repo", "out", "name", "data", "threads", "device", "resume"}
_MISSING = object()


def same_training(
    recorded: dict[str, Any], expected: dict[str, Any], absent: dict[str, Any], ignored: set[str]
) -> bool:
    """Whether a recorded training config is the one expected, on every field but `ignored`.

    A field the record lacks was added to the trainer after that run, which then behaved as the
    field's default (`absent`) does: new fields default to the old behaviour."""
    return all(recorded.get(k, absent.get(k, _MISSING)) == v for k, v in expected.items() if k not in ignored)


class Experiment:
    def __init__(self, cfg: ExperimentConfig) -> None:
        self.cfg, self.plan = cfg, make_plan(cfg)
        self.out = cfg.out
        self.repo = self.out / "models"
        self.timings: dict[str, dict[str, Any]] = {}
        self.started_at = datetime.now(UTC).isoformat(timespec="seconds")

    def say(self, text: str) -> None:
        print(text, flush=True)

    def stage(self, number: int, title: str) -> float:
        self.say(f"\n== {number}/5 {title} ==")
        return time.monotonic()

    def timed(self, name: str, start: float, **notes: Any) -> None:
        self.timings[name] = {"seconds": round(time.monotonic() - start, 1), **notes}
        history_path = self.out / "timings.json"
        try:
            history = json.loads(history_path.read_text())
        except (OSError, json.JSONDecodeError):
            history = []
        history = [h for h in history if h.get("started_at") != self.started_at]
        history.append({"started_at": self.started_at, "stages": self.timings})
        write_json(history_path, history)

    def pool(self, stage: str) -> JobPool:
        return JobPool(stage, self.plan.jobs, self.cfg.progress_every_s, self.say)

    # ------------------------------------------------------------------ 1. dataset

    def collect(self) -> Path:
        from sim.collect import DEFAULTS
        from sim.dataset import Dataset, DatasetError

        start = self.stage(1, "dataset")
        cfg, plan = self.cfg, self.plan
        if cfg.data is not None:
            try:
                manifest = Dataset.open(cfg.data).manifest
            except DatasetError as exc:
                raise UsageError(f"--data: {exc}") from exc
            if manifest.get("env") != cfg.env:
                raise UsageError(
                    f"--data: {cfg.data} holds {manifest.get('env')!r} episodes, not --env {cfg.env!r}"
                )
            self.say(f"using the dataset given by --data: {cfg.data}")
            self.timed("collect", start, reused=True)
            return cfg.data
        if cfg.env not in DEFAULTS:
            raise UsageError(f"--env: unknown environment {cfg.env!r} (choose from {', '.join(DEFAULTS)})")
        wanted: dict[str, Any] = {
            "env": cfg.env,
            "episodes": plan.episodes or DEFAULTS[cfg.env].episodes,
            "length": cfg.length or DEFAULTS[cfg.env].length,
            "image_size": plan.size,
            "seed": cfg.data_seed,
        }
        path = self.out / "data" / cfg.env
        try:
            manifest = Dataset.open(path).manifest
        except DatasetError:
            manifest = {}
        if all(manifest.get(k) == v for k, v in wanted.items()):
            self.say(f"reusing {path}: its manifest matches {wanted}")
            self.timed("collect", start, reused=True)
            return path
        args = ["--env", cfg.env, "--episodes", str(wanted["episodes"]), "--length", str(wanted["length"])]
        args += ["--size", str(plan.size), "--seed", str(cfg.data_seed), "--workers", str(plan.jobs)]
        job = Job(f"collect {cfg.env}", dpn_command("collect", *args, "--out", str(path), "--overwrite"),
                  self.out / "data" / "collect.log", float(wanted["episodes"]), None)  # fmt: skip
        self._check(self.pool("collect").run([job]))
        self.timed("collect", start, reused=False)
        return path

    # ------------------------------------------------------------------ 2. models

    def _train_args(self, method: str, data: Path) -> list[str]:
        cfg = self.cfg
        args = [
            "--data", str(data), "--method", method, "--preset", cfg.preset, "--repo", str(self.repo),
            "--name", method, "--out", str(self.out / "train" / method), "--seed", str(cfg.train_seed),
            "--threads", "1",
        ]  # fmt: skip
        return args + (["--steps", str(cfg.train_steps)] if cfg.train_steps else [])

    def _expected_training(self, method: str, data: Path, manifest: dict[str, Any]) -> dict[str, Any]:
        # The trainer's own parser and serialiser: what `dpn train` will record for these arguments,
        # with the fields it fills in from the dataset (image size; state size when it joins the state).
        from trainer.run_state import config_dict
        from trainer.train import parse_config

        config = parse_config(self._train_args(method, data))
        encoder = dataclasses.replace(config.encoder, image_size=int(manifest["image_size"]))
        config = dataclasses.replace(config, encoder=encoder)
        if getattr(config, "join_state", False):
            config = dataclasses.replace(config, state_dim=int(manifest["state_dim"]))
        return config_dict(config)

    def train(self, data: Path) -> dict[str, dict[str, Any]]:
        from metric.checkpoint import list_versions, read_manifest, version_path
        from sim.dataset import Dataset
        from trainer.config import TrainConfig
        from trainer.run_state import RESUME_FREE_FIELDS, STATE_JSON, config_dict

        start = self.stage(2, f"train {', '.join(self.plan.methods)} ({self.cfg.preset} preset)")
        dataset = Dataset.open(data)
        absent = config_dict(TrainConfig())  # what a record made before a field existed means by it
        jobs, reused = [], []
        for method in self.plan.methods:
            expected = self._expected_training(method, data, dataset.manifest)
            versions = list_versions(self.repo, method)
            if versions:
                manifest = read_manifest(version_path(self.repo, method, versions[-1]))
                # Compared on the config's fields: what the trainer records beyond them (e.g. how many
                # processes trained it) says how it ran, not what it learns.
                recorded = manifest.training_config
                same = same_training(recorded, expected, absent, LOCATION_FIELDS)
                if same and manifest.dataset_fingerprint == dataset.fingerprint:
                    self.say(f"reusing {method} version {versions[-1]}: same training config and dataset")
                    reused.append(method)
                    continue
            args = self._train_args(method, data)
            run_dir = self.out / "train" / method
            try:
                state = json.loads((run_dir / STATE_JSON).read_text())
                saved = state["config"]
                if (
                    same_training(saved, expected, absent, RESUME_FREE_FIELDS)
                    and state.get("dataset_fingerprint", dataset.fingerprint) == dataset.fingerprint
                    and int(state["step"]) <= int(expected["steps"])
                ):
                    args.append("--resume")
                    self.say(f"{method}: resuming the interrupted training in {run_dir}")
            except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError):
                pass
            total = float(expected["steps"])
            progress = lambda d=run_dir: last_csv_value(d / "train.csv", "step")  # noqa: E731
            jobs.append(
                Job(f"train {method}", dpn_command("train", *args), run_dir / "train.log", total, progress)
            )
        finished = self.pool("train").run(jobs) if jobs else []
        self._check(finished)
        models = {}
        for method in self.plan.methods:
            version = list_versions(self.repo, method)[-1]
            manifest = read_manifest(version_path(self.repo, method, version))
            trained = next((j for j in finished if j.name == f"train {method}"), None)
            models[method] = {
                "name": method, "version": version, "weights_sha256": manifest.weights_sha256,
                "image_size": manifest.input.image_size, "steps_trained": manifest.steps_trained,
                "reward_transform": manifest.reward_transform,
                "dataset_fingerprint": manifest.dataset_fingerprint, "reused": method in reused,
                "train_seconds": round(trained.seconds, 1) if trained else None,
                "validation_metrics": manifest.validation_metrics,
            }  # fmt: skip
        self.timed("train", start, trained=[j.name for j in finished], reused=reused)
        return models

    # ------------------------------------------------------------------ 3. service

    @contextmanager
    def service(self, models: dict[str, dict[str, Any]]) -> Iterator[Service]:
        start = self.stage(3, f"serve {len(models)} models on loopback ({self.cfg.transport})")
        folder = self.out / "service"
        with serve(self.repo, folder, self.cfg.transport, models) as service:
            sizes = sorted({int(m["image_size"]) for m in models.values()})
            for goal_id in register_goals(service, self.cfg.env, self.plan.tasks, sizes):
                self.say(f"registered goal {goal_id} (PUT /v1/goals)")
            where = f", zenoh {service.zenoh_endpoint}" if service.zenoh_endpoint else ""
            self.say(f"service up at {service.url}{where} (log: {folder / 'serve.log'})")
            self.timed("serve", start)
            yield service

    # ------------------------------------------------------------------ 4. SAC

    def run_spec(
        self, run: Run, models: dict[str, dict[str, Any]], service: Service | None, size: int
    ) -> dict[str, Any]:
        cfg = self.cfg
        model = models.get(run.method)
        if run.method == ORACLE:
            reward, connect, transport = "env", [], "env"
        elif cfg.transport == "zenoh":
            reward, connect, transport = "zenoh", [service.zenoh_endpoint] if service else [], "zenoh"
        else:
            reward, connect, transport = (service.url if service else ""), [], "http"
        # The transform is part of a learned run's spec (it changes its rewards, so a run made with
        # another one is not reused); the oracle's spec has none: its reward is the env's either way.
        # The model's own transform is in it too: it is the reward when none is asked for.
        transform = (
            {}
            if run.method == ORACLE or model is None
            else {"reward_transform": cfg.reward_transform, "served_transform": model["reward_transform"]}
        )
        return transform | {
            "env": cfg.env, "task": run.task, "seed": run.seed, "method": run.method,
            "model": model["name"] if model else None, "version": model["version"] if model else None,
            "weights_sha256": model["weights_sha256"] if model else None,
            "reward": reward, "zenoh_connect": connect, "transport": transport,
            "steps": cfg.rl_steps, "learning_starts": cfg.learning_starts, "train_freq": cfg.train_freq,
            "gradient_steps": cfg.gradient_steps, "eval_every": cfg.eval_every,
            "eval_episodes": cfg.eval_episodes, "image_size": model["image_size"] if model else size,
        }  # fmt: skip

    def sac(
        self, runs: list[Run], models: dict[str, dict[str, Any]], service: Service | None, size: int
    ) -> None:
        start = self.stage(
            4,
            f"SAC: {len(runs)} runs of {self.cfg.rl_steps} env steps, {self.plan.jobs} at a time; "
            f"learned-metric reward: {self.cfg.reward_transform or 'as each model serves it'}",
        )
        jobs = []
        for run in runs:
            folder = run.folder(self.out)
            spec = self.run_spec(run, models, service, size)
            shutil.rmtree(folder, ignore_errors=True)  # a half-finished run starts over: SAC has no resume
            write_json(folder / SPEC, spec)
            progress = lambda f=folder: read_progress(f / PROGRESS)  # noqa: E731
            command = [sys.executable, "-m", "dpn.experiment_run", str(folder)]
            # An oracle run makes no service calls: it goes at its own pace, so the ETA groups runs by method.
            job = Job(run.key, command, folder / "run.log", float(self.cfg.rl_steps), progress, run.method)
            jobs.append(job)

        def final(job: Job) -> str:
            done = json.loads((self.out / "runs" / job.name / DONE).read_text())
            return f"(final true distance {done['result']['final_goal_distance']:.4f} m)"

        self._check(self.pool("sac").run(jobs, on_done=final))
        self.timed("sac", start, ran=len(runs))

    # ------------------------------------------------------------------ the whole experiment

    def run(self) -> int:
        total_start = time.monotonic()
        self.out.mkdir(parents=True, exist_ok=True)
        data = self.collect()
        models = self.train(data)
        from sim.dataset import Dataset

        size = int(Dataset.open(data).manifest["image_size"])
        runs = planned_runs(self.plan)
        todo = [r for r in runs if not run_is_done(r.folder(self.out), self.run_spec(r, models, None, size))]
        self.say(f"\nSAC runs: {len(runs)} planned, {len(runs) - len(todo)} already done, {len(todo)} to run")
        needs_service = any(r.method != ORACLE for r in todo) or not all(
            distances_current(r.folder(self.out), models) for r in runs
        )
        if needs_service:
            with self.service(models) as service:
                if todo:
                    self.sac(todo, models, service, size)
                else:
                    self.say("\n== 4/5 SAC: every run is already done ==")
                measured = measure_rollouts(service, models, runs, self.out)
                self.say(f"every metric measured along {measured} final-policy rollouts, through the service")
        else:
            self.say("\n== 3-4/5 every SAC run and measurement is already done: no service needed ==")
        from dpn.experiment_report import write_report

        start = self.stage(5, "report")
        self.timings["total"] = {"seconds": round(time.monotonic() - total_start, 1)}
        paths = write_report(self.out, self.cfg, self.plan, models, runs, self.timings, data)
        self.timed("report", start)
        self.say((self.out / "results.md").read_text())
        self.say("wrote " + ", ".join(str(p) for p in paths))
        return 0

    def _check(self, finished: list[Job]) -> None:
        failed = [j for j in finished if j.returncode != 0]
        if failed:
            details = "\n".join(
                f"- {j.name} (exit {j.returncode}), {j.log}:\n{tail(j.log, 8)}" for j in failed
            )
            raise StageError(f"{len(failed)} of {len(finished)} jobs failed; rerun to retry them:\n{details}")


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main(argv: list[str]) -> int:
    # Defaults per env (pusher and rope: the oracle-tuned SAC settings, docs/results.md); flags override them.
    cfg = tyro.cli(ExperimentConfig, args=argv, prog="dpn experiment", default=env_defaults(argv))
    # `kill` (SIGTERM) stops it as Ctrl-C does: the running jobs and the service are stopped, not
    # orphaned. Background jobs of a non-interactive shell start with SIGINT ignored, so SIGTERM is
    # what schedulers and `timeout` send.
    # Restored on return, so a caller that runs it in-process (tests, `dpn demo`) keeps its own handler.
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if in_main_thread else None
    try:
        return Experiment(cfg).run()
    except UsageError as exc:
        print(f"dpn experiment: error: {exc}", file=sys.stderr)
        return 2
    except StageError as exc:
        print(f"dpn experiment: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ndpn experiment: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
