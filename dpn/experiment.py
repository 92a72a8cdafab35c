"""`dpn experiment`: the paper's simulated comparison end to end, through our own service.

    dpn experiment --env reacher --methods dpn,inverse,vae,pixel --tasks 0,1,2 --seeds 0,1,2 \
        --preset cpu --rl-steps 20000 --transport zenoh --out runs/reacher-cpu

Stages, each visible with its progress and ETA, each skipped when its output is already there:
1. collect the random dataset (`dpn collect`), or reuse <out>/data/<env> if its manifest matches;
2. train one model per method (`dpn train --config <out>/train/<method>/job.json`, a TrainConfig) into
   <out>/models, or reuse the latest version when its training config and dataset fingerprint match
   (an interrupted training resumes; dpn/experiment_train.py);
3. serve every model on loopback (`dpn serve`, free ports; also through `--zenoh-router`, for runs on
   other machines) and register each task's goal image;
4. run SAC per method x task x seed with rewards from the service over Zenoh or HTTP, plus the
   `oracle` row on the env's own reward, in parallel processes (the learned metrics' SAC reward is
   each model's served one, or the one `--reward-transform` asks the service for); each run is a
   spec.json (dpn/sac_run_spec.py), and a run with a matching done.json is not run again, so an
   interrupted experiment resumes where it stopped;
5. measure every metric along each final policy's rollout (through the service), and write
   results.md, results.json, distance_vs_steps.png and metric_along_trajectory.png.

Training and SAC runs are jobs of a pool: subprocesses on this machine, or with `--backend ray`
the same commands as Ray tasks on a cluster sharing `--out` (dpn/experiment_ray.py; docs/deploy.md,
"Experiments on a Ray cluster"), so skipping, resuming and the report do not depend on where they ran.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clients.sac_options import SacOptions
from dpn.experiment_defaults import parse_experiment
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
    write_json,
)
from dpn.experiment_service import (
    LoopbackService,
    StageError,
    distances_current,
    measure_rollouts,
    register_goals,
    serve,
    tail,
)
from dpn.experiment_train import (
    TRAIN_JOB,
    expected_training,
    model_record,
    resumable,
    reusable_version,
    training_job,
)
from dpn.sac_run_spec import SacRunSpec

if TYPE_CHECKING:
    from trainer.config import TrainConfig


class Experiment:
    def __init__(self, cfg: ExperimentConfig) -> None:
        self.cfg, self.plan = cfg, make_plan(cfg)
        self.out = cfg.out
        self.repo = self.out / "models"
        self.timings: dict[str, dict[str, Any]] = {}
        self.started_at = datetime.now(UTC).isoformat(timespec="seconds")
        self.resources = ExitStack()  # what the run holds until it ends: the Ray connection
        self.ray_joined = False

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
        """The local pool, or with --backend ray the cluster's (joined on first use: a resumed
        experiment with nothing left to run never starts Ray). `dpn collect` is one job that
        spreads over this machine's cores itself: it stays local."""
        if self.cfg.backend != "ray" or stage == "collect":
            return JobPool(stage, self.plan.jobs, self.cfg.progress_every_s, self.say)
        from dpn import experiment_ray  # the only import of ray, and only for this backend

        if not self.ray_joined:
            self.resources.enter_context(experiment_ray.connected(self.cfg, self.say))
            self.ray_joined = True
        return experiment_ray.pool(stage, self.cfg, self.say)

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

    def train(self, data: Path) -> dict[str, dict[str, Any]]:
        from sim.dataset import Dataset
        from trainer.config import write_config

        start = self.stage(2, f"train {', '.join(self.plan.methods)} ({self.cfg.preset} preset)")
        dataset = Dataset.open(data)
        jobs, reused = [], []
        for method in self.plan.methods:
            job = training_job(self.cfg, method, data, self.repo, self.out / "train" / method)
            expected = expected_training(job, dataset.manifest)
            version = reusable_version(self.repo, method, expected, dataset.fingerprint)
            if version is not None:
                self.say(f"reusing {method} version {version}: same training config and dataset")
                reused.append(method)
                continue
            run_dir = self.out / "train" / method
            if resumable(job, expected, dataset.fingerprint):
                job = dataclasses.replace(job, resume=True)
                self.say(f"{method}: resuming the interrupted training in {run_dir}")
            run_dir.mkdir(parents=True, exist_ok=True)
            write_config(run_dir / TRAIN_JOB, job)
            progress = lambda d=run_dir: last_csv_value(d / "train.csv", "step")  # noqa: E731
            command = dpn_command("train", "--config", str(run_dir / TRAIN_JOB))
            retry = functools.partial(resume_if_possible, job, expected, dataset.fingerprint)
            jobs.append(Job(f"train {method}", command, run_dir / "train.log", float(job.steps), progress,
                            gpus=self.cfg.train_gpus, before_retry=retry))  # fmt: skip
        finished = self.pool("train").run(jobs) if jobs else []
        self._check(finished)
        trained = {j.name.removeprefix("train "): j.seconds for j in finished}
        models = {m: model_record(self.repo, m, m in reused, trained.get(m)) for m in self.plan.methods}
        self.timed("train", start, trained=[j.name for j in finished], reused=reused)
        return models

    # ------------------------------------------------------------------ 3. service

    @contextmanager
    def service(self, models: dict[str, dict[str, Any]]) -> Iterator[LoopbackService]:
        start = self.stage(3, f"serve {len(models)} models on loopback ({self.cfg.transport})")
        folder = self.out / "service"
        with ExitStack() as running:
            with router_for_serve(self.cfg.zenoh_router):
                service = running.enter_context(serve(self.repo, folder, self.cfg.transport, models))
            sizes = sorted({int(m["image_size"]) for m in models.values()})
            for goal_id in register_goals(service, self.cfg.env, self.plan.tasks, sizes):
                self.say(f"registered goal {goal_id} (PUT /v1/goals)")
            where = f", zenoh {service.zenoh_endpoint}" if service.zenoh_endpoint else ""
            where += f" and through the router {self.cfg.zenoh_router}" if self.cfg.zenoh_router else ""
            self.say(f"service up at {service.url}{where} (log: {folder / 'serve.log'})")
            self.timed("serve", start)
            yield service

    # ------------------------------------------------------------------ 4. SAC

    def run_spec(
        self, run: Run, models: dict[str, dict[str, Any]], service: LoopbackService | None, size: int
    ) -> SacRunSpec:
        cfg = self.cfg
        model = models.get(run.method)
        connect: tuple[str, ...]
        if run.method == ORACLE:
            reward, connect, transport = "env", (), "env"
        elif cfg.transport == "zenoh":
            # Through the router where there is one: the service's own endpoint is on loopback.
            endpoint = cfg.zenoh_router or (service.zenoh_endpoint if service else None)
            reward, connect, transport = "zenoh", (endpoint,) if endpoint else (), "zenoh"
        else:
            reward, connect, transport = (service.url if service else ""), (), "http"
        # The transform is part of a learned run's spec (it changes its rewards, so a run made with
        # another one is not reused); the oracle's spec has none: its reward is the env's either way.
        # The model's own transform is in it too: it is the reward when none is asked for.
        learned = run.method != ORACLE and model is not None
        return SacRunSpec(
            env=cfg.env, task=run.task, seed=run.seed, method=run.method,
            model=model["name"] if model else None, version=model["version"] if model else None,
            weights_sha256=model["weights_sha256"] if model else None,
            reward=reward, zenoh_connect=connect, transport=transport,
            steps=cfg.rl_steps, sac=SacOptions.of(cfg), image_size=model["image_size"] if model else size,
            reward_transform=cfg.reward_transform if learned else None,
            served_transform=model["reward_transform"] if learned and model else None,
        )  # fmt: skip

    def sac(
        self, runs: list[Run], models: dict[str, dict[str, Any]], service: LoopbackService | None, size: int
    ) -> None:
        start = self.stage(
            4,
            f"SAC: {len(runs)} runs of {self.cfg.rl_steps} env steps, {self.plan.jobs} at a time; "
            f"learned-metric reward: {self.cfg.reward_transform or 'as each model serves it'}",
        )
        jobs = []
        for run in runs:
            folder = run.folder(self.out)
            shutil.rmtree(folder, ignore_errors=True)  # a half-finished run starts over: SAC has no resume
            self.run_spec(run, models, service, size).write(folder)
            progress = lambda f=folder: read_progress(f / PROGRESS)  # noqa: E731
            command = [sys.executable, "-m", "dpn.experiment_run", str(folder)]
            # An oracle run makes no service calls: it goes at its own pace, so the ETA groups runs by method.
            job = Job(run.key, command, folder / "run.log", float(self.cfg.rl_steps), progress, run.method,
                      before_retry=functools.partial(start_over, folder))  # fmt: skip
            jobs.append(job)

        def final(job: Job) -> str:
            done = json.loads((self.out / "runs" / job.name / DONE).read_text())
            return f"(final true distance {done['result']['final_goal_distance']:.4f} m)"

        self._check(self.pool("sac").run(jobs, on_done=final))
        self.timed("sac", start, ran=len(runs))

    # ------------------------------------------------------------------ the whole experiment

    def run(self) -> int:
        with self.resources:
            return self._run()

    def _run(self) -> int:
        total_start = time.monotonic()
        self.out.mkdir(parents=True, exist_ok=True)
        data = self.collect()
        models = self.train(data)
        from sim.dataset import Dataset

        size = int(Dataset.open(data).manifest["image_size"])
        runs = planned_runs(self.plan)
        todo = [r for r in runs if not self.run_spec(r, models, None, size).is_done(r.folder(self.out))]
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


def start_over(folder: Path) -> None:
    """Before a SAC run is tried again: only its spec and its log (every attempt's) are kept."""
    for path in folder.iterdir():
        if path.name not in (SPEC, "run.log"):
            shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)


def resume_if_possible(job: TrainConfig, expected: dict[str, Any], fingerprint: str) -> None:
    """Before a training is tried again: resume from the state the failed attempt saved, if any."""
    from trainer.config import write_config

    if resumable(job, expected, fingerprint):
        assert job.out is not None
        write_config(Path(job.out) / TRAIN_JOB, dataclasses.replace(job, resume=True))


@contextmanager
def router_for_serve(router: str | None) -> Iterator[None]:
    """`dpn serve` started in this block also connects to `router` (its DPN_ZENOH_CONNECT setting,
    docs/service.md), so runs on other nodes reach it; the variable is this block's only."""
    if router is None:
        yield
        return
    before = os.environ.get("DPN_ZENOH_CONNECT")
    os.environ["DPN_ZENOH_CONNECT"] = router
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("DPN_ZENOH_CONNECT", None)
        else:
            os.environ["DPN_ZENOH_CONNECT"] = before


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main(argv: list[str]) -> int:
    # Defaults per env (pusher and rope: the oracle-tuned SAC settings, docs/results.md); flags override them.
    return run_experiment(parse_experiment(argv))


def run_experiment(cfg: ExperimentConfig) -> int:
    """Run the experiment `cfg` describes, as `dpn experiment` does (its exit code)."""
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
