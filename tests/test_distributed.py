"""Data-parallel `dpn train` on 2 CPU processes (gloo): one export, same format, identical ranks."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

import sim.collect
from metric.checkpoint import list_versions, load_version, read_manifest, version_path
from trainer.distributed import free_port, state_sha256
from trainer.run_state import RANKS_JSON
from trainer.train import main

FAST = ["--preset", "tiny", "--val-every", "10", "--log-every", "5", "--save-every", "10"]


@pytest.fixture(scope="module")
def reacher(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data") / "reacher"
    assert sim.collect.main(["--env", "reacher", "--episodes", "40", "--size", "32", "--out", str(out)]) == 0
    return out


def args(data: Path, tmp: Path, name: str, steps: int) -> list[str]:
    return [
        *("--data", str(data), "--repo", str(tmp / "models"), "--name", name),
        *("--out", str(tmp / f"run-{name}"), "--val-segments", "32", "--steps", str(steps), "--threads", "1"),
        *FAST,
    ]  # fmt: skip


def check_distributed_export(tmp: Path, name: str, reference: dict) -> None:
    """Exactly one version, in the single-process format, equal to every rank's final weights."""
    repo = tmp / "models"
    assert list_versions(repo, name) == [1]
    path = version_path(repo, name, 1)
    manifest = read_manifest(path).model_dump()
    assert set(manifest) == set(reference)
    assert set(manifest["training_config"]) == set(reference["training_config"])
    assert set(manifest["validation_metrics"]) == set(reference["validation_metrics"])
    assert manifest["training_config"]["world_size"] == 2
    assert manifest["architecture"] == reference["architecture"]
    loaded = load_version(path)
    ranks = json.loads((tmp / f"run-{name}" / RANKS_JSON).read_text())
    assert ranks["world_size"] == 2
    # Each rank sampled its own episodes: equal weights at the end mean the gradients were averaged.
    assert ranks["encoder_sha256"] == [state_sha256(loaded.encoder)] * 2
    assert len(set(ranks["model_sha256"])) == 1


def test_nproc_2_exports_one_version_like_a_single_process(reacher: Path, tmp_path: Path) -> None:
    assert main(args(reacher, tmp_path, "single", 2)) == 0
    reference = read_manifest(version_path(tmp_path / "models", "single", 1)).model_dump()
    assert reference["training_config"]["world_size"] == 1
    assert main([*args(reacher, tmp_path, "ddp", 30), "--nproc", "2"]) == 0
    check_distributed_export(tmp_path, "ddp", reference)


def test_torchrun_runs_the_module_on_2_ranks(reacher: Path, tmp_path: Path) -> None:
    assert main(args(reacher, tmp_path / "ref", "single", 1)) == 0
    reference = read_manifest(version_path(tmp_path / "ref" / "models", "single", 1)).model_dump()
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        f"--master_port={free_port()}",
    ]
    job = subprocess.Popen(
        [*command, "-m", "trainer.train", *args(reacher, tmp_path, "ddp", 12)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        output, _ = job.communicate(timeout=120)
    finally:
        if job.poll() is None:  # torchrun's ranks are in its session: end them with it
            os.killpg(job.pid, signal.SIGKILL)
            job.wait()
    assert job.returncode == 0, output[-2000:]
    check_distributed_export(tmp_path, "ddp", reference)


@pytest.mark.parametrize("nproc", ["0", "-1"])
def test_bad_nproc_is_one_line_and_exit_2(
    reacher: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], nproc: str
) -> None:
    assert main([*args(reacher, tmp_path, "bad", 2), "--nproc", nproc]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--nproc" in err and "Traceback" not in err
    assert not (tmp_path / "models").exists()
