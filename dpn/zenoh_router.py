"""`dpn zenoh-router`: a Zenoh router from the eclipse-zenoh wheel, for tests and offline installs.

Production runs the `eclipse/zenoh` image (zenohd) with deploy/zenoh-router.json5; where no image can
be pulled, this command routes between the same clients and peers with the same config file: a
Python session in `mode: "router"` forwards queries and liveliness between the sessions connected
to it, as zenohd does (docs/deploy.md, "A router without the zenoh image").

With `--zenoh-tls-ca/--zenoh-tls-cert/--zenoh-tls-key` every link is mutual TLS (metric/zenoh_config.py);
deploy/zenoh-router-acl.json5 adds access control by certificate name.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tyro

from metric.zenoh_config import MULTICAST_SCOUTING, ZenohTLS, zenoh_config

log = logging.getLogger("dpn.zenoh_router")


@dataclass(frozen=True)
class RouterConfig:
    """Route Zenoh traffic between the service, sim workers and learners until SIGTERM or Ctrl-C."""

    config: Path | None = None
    """A Zenoh JSON5 config file to start from (e.g. deploy/zenoh-router.json5); the flags go on top."""
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    """Endpoints to listen on (`tcp/0.0.0.0:7447` to accept other machines)."""
    connect: list[str] = field(default_factory=list)
    """Other routers to connect to (several machines: docs/deploy.md)."""
    scouting: bool = MULTICAST_SCOUTING
    """Multicast scouting (off: endpoints are explicit, as in a Docker network or a locked-down host)."""
    zenoh_tls_ca: Path | None = None
    """CA certificate (PEM) for mutual TLS: with the two below, every link is tls/ and its peer must
    show a certificate this CA signed. Named like every command's flags, so one set serves all."""
    zenoh_tls_cert: Path | None = None
    """This router's certificate (PEM), signed by the CA; it must name the host clients connect to."""
    zenoh_tls_key: Path | None = None
    """The private key (PEM) of --zenoh-tls-cert."""


def run(config: RouterConfig, stop: threading.Event) -> None:
    import zenoh

    tls = ZenohTLS.from_flags(config.zenoh_tls_ca, config.zenoh_tls_cert, config.zenoh_tls_key)
    conf = zenoh_config("router", config.listen, config.connect, config.scouting, config.config, tls)
    with zenoh.open(conf) as session:
        log.info("zenoh router %s listening on %s", session.zid(), ", ".join(config.listen))
        stop.wait()
    log.info("zenoh router stopped")


def main(argv: list[str]) -> int:
    config = tyro.cli(RouterConfig, args=argv, prog="dpn zenoh-router")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        run(config, stop)
    except Exception as exc:  # zenoh reports a bad endpoint or a taken port as a plain exception
        print(f"dpn zenoh-router: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
