"""Command-line Zenoh settings -> `zenoh.Config`: the one helper behind every command's Zenoh flags.

`dpn serve` (`--zenoh-*`, `DPN_ZENOH_*`), `dpn sim-worker` (`--zenoh-*`), `dpn rl` (`--zenoh-connect`),
`dpn zenoh-router` (`--listen`, `--connect`, `--scouting`, `--config`) and the clients all build their
session here, with one default: multicast scouting off, so that a session talks only to the endpoints
it names. That is what a Docker network (which has no multicast), a locked-down host and the tests
need; on a LAN, `--zenoh-scouting` lets peers find each other without endpoints.

Mutual TLS (`--zenoh-tls-ca/--zenoh-tls-cert/--zenoh-tls-key`, `DPN_ZENOH_TLS_*`, `ZenohTLS`) is
mapped onto Zenoh's `transport/link/tls` here and nowhere else: the same certificate for the links a
session accepts and the ones it opens, peers' certificates required and checked against the CA, and
the server's name checked against its certificate. A session with TLS accepts no plaintext endpoint,
and one that names no listen endpoint listens on none: Zenoh's default would be a plaintext
`tcp/[::]:0` on every interface, a door around the TLS one (docs/deploy.md, "Several machines").
"""

from __future__ import annotations

import ipaddress
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    import zenoh

ZenohMode = Literal["peer", "client", "router"]

MULTICAST_SCOUTING = False
"""The default of every Zenoh scouting flag (commands and clients): endpoints are explicit."""

TLS_FLAGS = "--zenoh-tls-ca, --zenoh-tls-cert and --zenoh-tls-key"


@dataclass(frozen=True)
class ZenohTLS:
    """PEM files for mutual TLS: the CA that signs every party, this party's certificate and its key."""

    ca: Path
    cert: Path
    key: Path

    @classmethod
    def from_flags(cls, ca: Path | None, cert: Path | None, key: Path | None) -> ZenohTLS | None:
        """The three flags as one setting: None when none is given; all three, or ValueError."""
        given = [path for path in (ca, cert, key) if path is not None]
        if not given:
            return None
        if ca is None or cert is None or key is None:
            raise ValueError(f"mutual TLS needs all three of {TLS_FLAGS}")
        for path in (ca, cert, key):
            if not path.is_file():
                raise ValueError(f"TLS file {str(path)!r} does not exist ({TLS_FLAGS})")
        return cls(ca, cert, key)

    def link_settings(self) -> dict[str, Any]:
        """Zenoh's `transport/link/tls` section."""
        return {
            "root_ca_certificate": str(self.ca),
            "listen_certificate": str(self.cert),
            "listen_private_key": str(self.key),
            "connect_certificate": str(self.cert),
            "connect_private_key": str(self.key),
            "enable_mtls": True,  # the other side must show a certificate signed by `ca`
            "verify_name_on_connect": True,  # and a server's must name the host connected to
        }


def zenoh_config(
    mode: ZenohMode = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    multicast_scouting: bool = MULTICAST_SCOUTING,
    config_file: Path | None = None,
    tls: ZenohTLS | None = None,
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
    if tls is not None:
        _secure(config, tls)
    return config


def _endpoints(config: zenoh.Config, key: str) -> list[str] | None:
    """The endpoints under `key`; None where they are still Zenoh's per-mode defaults."""
    value = json.loads(config.get_json(key))
    if isinstance(value, dict):  # {"router": [...], "peer": [...]}: nobody named any
        return None
    return list(value or [])


def _secure(config: zenoh.Config, tls: ZenohTLS) -> None:
    config.insert_json5("transport/link/tls", json.dumps(tls.link_settings()))
    for key in ("listen/endpoints", "connect/endpoints"):
        endpoints = _endpoints(config, key)
        if endpoints is None:
            config.insert_json5(key, "[]")  # no plaintext default listener (see the module docstring)
            continue
        plain = [e for e in endpoints if not e.startswith("tls/")]
        if plain:
            raise ValueError(
                f"with mutual TLS every Zenoh endpoint must be tls/<host>:<port>, got {', '.join(plain)}"
            )


def is_loopback(host: str) -> bool:
    """Whether a bind address or host name stays on this machine (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a name: it may resolve to any interface
        return False


def endpoint_host(endpoint: str) -> str:
    """The host of a Zenoh endpoint: tcp/10.0.0.5:7447 -> 10.0.0.5, tls/[::1]:7447#iface=lo -> [::1]."""
    address = endpoint.split("/", 1)[-1].split("#", 1)[0].split("?", 1)[0]
    return address.rsplit(":", 1)[0]


def unreachable_warning(
    listen: Sequence[str], connect: Sequence[str], multicast_scouting: bool, config_file: Path | None
) -> str | None:
    """Why no other session could find one made with these flags, or None when one can."""
    if listen or connect or multicast_scouting or config_file is not None:
        return None
    return (
        "zenoh: no listen or connect endpoint and multicast scouting is off, so no other process can "
        "reach this session: name an endpoint (e.g. listen on tcp/0.0.0.0:7447, or connect to "
        "tcp/<router>:7447), or turn multicast scouting on where peers share a LAN"
    )
