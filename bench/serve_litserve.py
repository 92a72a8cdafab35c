"""The peer of bench/serve.py: the same encoder version behind LitServe (`pip install -e '.[bench]'`).

Run by bench/serve.py as a subprocess: `python bench/serve_litserve.py VERSION_DIR PORT PRECISION
THREADS MAX_BATCH`. Requests are JSON, as LitServe's own request path is: `{"npy": <base64 npy>}`
(its fastest form, one array) or `{"images": [<base64 PNG>, ...]}` (our JSON form); the reply is
`{"embeddings": [[...], ...]}`. MAX_BATCH > 1 turns on LitServe's dynamic batching (2 ms timeout),
with each request holding one block of images.
"""

from __future__ import annotations

import base64
import sys
from pathlib import Path
from typing import Any

import litserve as ls
import numpy as np
import torch

from metric.checkpoint import load_version
from metric.malloc import keep_freed_memory
from metric.wire import decode_npy, decode_png_batch


class EncoderAPI(ls.LitAPI):
    """Embeds uint8 [N, H, W, 3] images with one version from the model repository."""

    def __init__(self, path: Path, precision: str, threads: int, max_batch: int, keep_freed: bool) -> None:
        super().__init__(max_batch_size=max_batch, batch_timeout=0.002 if max_batch > 1 else 0.0)
        self.path, self.bf16, self.threads, self.keep_freed = path, precision == "bf16", threads, keep_freed

    def setup(self, device: str) -> None:
        torch.set_num_threads(self.threads)
        if self.keep_freed:  # the same malloc settings as our service: the peer gets every advantage we have
            keep_freed_memory()
        self.encoder = load_version(self.path).encoder

    def decode_request(self, request):  # LitServe reads an annotation here as the body type: none
        if "npy" in request:
            return np.array(decode_npy(base64.b64decode(request["npy"])))
        return decode_png_batch(request["images"])

    def batch(self, inputs: list[np.ndarray]) -> tuple[np.ndarray, list[int]]:
        return np.concatenate(inputs), [len(x) for x in inputs]

    def predict(self, x: Any) -> Any:
        images, counts = x if isinstance(x, tuple) else (x, None)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            out = self.encoder(torch.from_numpy(images)).float().numpy()
        return out if counts is None else (out, counts)

    def unbatch(self, output: tuple[np.ndarray, list[int]]) -> list[np.ndarray]:
        out, counts = output
        return list(np.split(out, np.cumsum(counts)[:-1]))

    def encode_response(self, output: np.ndarray) -> dict[str, Any]:
        return {"embeddings": output.tolist()}


def main(argv: list[str]) -> int:
    path, port, precision, threads, max_batch, keep_freed = (
        Path(argv[0]),
        int(argv[1]),
        argv[2],
        int(argv[3]),
        int(argv[4]),
        argv[5] == "keep-freed",
    )
    torch.set_num_threads(threads)
    server = ls.LitServer(
        EncoderAPI(path, precision, threads, max_batch, keep_freed), accelerator="cpu", workers_per_device=1
    )
    server.run(
        host="127.0.0.1", port=port, num_api_servers=1, generate_client_file=False, log_level="warning"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
