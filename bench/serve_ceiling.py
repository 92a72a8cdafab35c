"""The ceiling of bench/serve.py: the encoder version in the benchmark process, under torch or ONNX
Runtime, as the service runs it; every measurement is kept, so that each server row is divided by
the ceiling measured just before it."""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from serve_load import Row, images_of, measure, median_row  # a sibling module: bench/ is on sys.path

from metric.checkpoint import load_version, version_path


class CeilingSettings(Protocol):
    """What of bench/serve.py's Config the ceiling uses."""

    image_size: int
    seconds: float
    threads: int


class Ceiling:
    """`encoder(images)` in this process at each (runtime, precision, batch); every measurement is kept."""

    def __init__(self, repo: Path, cfg: CeilingSettings) -> None:
        self.loaded = load_version(version_path(repo, "bench", 1))
        self.encoder = self.loaded.encoder
        self.repo = repo
        self.cfg = cfg
        self.measured: dict[tuple[str, str, int], list[Row]] = {}
        self._onnx: Any = None

    def onnx(self) -> Any:
        """The version under ONNX Runtime, as the service runs it (same export, cache and options);
        the servers find the export in the same cache and check it again."""
        if self._onnx is None:
            from metric.onnx_export import ExportKey, cached_export
            from service.runtime import OnnxRunner

            key = ExportKey(self.loaded.manifest.weights_sha256, self.cfg.image_size)
            exported = cached_export(self.encoder, key, self.repo.parent / "onnx")
            self._onnx = OnnxRunner(exported.model, self.cfg.threads)
        return self._onnx

    def measure(self, precision: str, batch: int, runtime: str = "torch") -> Row:
        images = images_of(batch, self.cfg.image_size)
        bf16 = precision == "bf16"

        def forward() -> np.ndarray:
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                return self.encoder(torch.from_numpy(images)).float().numpy()

        row = measure(
            "ceiling",
            precision,
            batch,
            partial(self.onnx(), images) if runtime == "onnx" else forward,
            self.cfg.seconds,
        )
        row.runtime = runtime
        self.measured.setdefault((runtime, precision, batch), []).append(row)
        return row

    def rows(self) -> list[Row]:
        """One row per (runtime, precision, batch): the median of every measurement of it."""
        out = []
        for rows in self.measured.values():
            med = median_row(rows)
            med.ratio = 1.0
            out.append(med)
        return out
