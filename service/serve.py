"""`dpn serve`: run the service with uvicorn."""

from __future__ import annotations

import logging

import tyro
import uvicorn
from pydantic import ValidationError

from service.app import create_app
from service.runtime import onnxruntime_available
from service.settings import Settings


def main(argv: list[str]) -> int:
    # Environment (DPN_*) first, the command line on top.
    try:
        settings = tyro.cli(Settings, default=Settings(), args=argv, prog="dpn serve")
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        print(
            f"dpn serve: setting {where!r} (--{where.replace('_', '-')} or DPN_{where.upper()}): {first['msg']}"
        )
        return 2
    if settings.runtime == "onnx" and not onnxruntime_available():
        # Asked for by name, so not quietly served by torch (auto does that, and says so per version).
        print(
            "dpn serve: --runtime onnx (DPN_RUNTIME) needs onnxruntime, which is not installed: "
            "pip install 'dpn-reward[onnx]', or use --runtime auto or torch"
        )
        return 2
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    app = create_app(settings)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level)
    return 0
