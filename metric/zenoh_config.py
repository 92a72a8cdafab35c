"""Command-line Zenoh settings -> `zenoh.Config`, shared by the service and its clients.

Zenoh's own defaults (peer mode, multicast scouting on) suit a LAN; tests and locked-down hosts turn
scouting off and name explicit `tcp/<host>:<port>` endpoints instead.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    import zenoh

ZenohMode = Literal["peer", "client", "router"]


def zenoh_config(
    mode: ZenohMode = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    multicast_scouting: bool = True,
    config_file: Path | None = None,
) -> zenoh.Config:
    """A Zenoh config: `config_file` (if any) first, then these flags on top of it."""
    import zenoh  # imported here so that importing this module stays cheap

    for endpoint in (*listen, *connect):
        if "/" not in endpoint:
            raise ValueError(f"Zenoh endpoint {endpoint!r} must look like tcp/127.0.0.1:7447")
    config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    return config
