"""Print the Zenoh keys of the live `dpn sim-worker`s under a prefix, for `dpn rl --worker-keys`.

Each sim worker declares a liveliness token on its key (docs/clients.md), so a scaled-out set of
workers (`docker compose up --scale sim-worker=8`, each keyed by its hostname) is found by asking
for `<prefix>/*`. Waits until at least `--expect` are live, then until no new one has appeared for
`--settle-s`, and prints them space-separated on stdout (sorted, so a rerun orders them the same).

    keys=$(python deploy/find_workers.py --connect tcp/router:7447 --expect 8)
    dpn rl --workers zenoh --worker-keys $keys ...
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from typing import Any


def live_keys(session: Any, prefix: str) -> set[str]:
    """Keys of the liveliness tokens directly under `prefix` (one chunk: dpn/sim/<name>)."""
    replies = session.liveliness().get(f"{prefix}/*", timeout=2.0)
    return {str(reply.ok.key_expr) for reply in replies if reply.ok is not None}


def wait_for_workers(
    session: Any, prefix: str, expect: int, wait_s: float, settle_s: float = 2.0
) -> list[str]:
    """At least `expect` live worker keys (all of them once the set is stable); TimeoutError if too few."""
    deadline = time.monotonic() + wait_s
    keys: set[str] = set()
    stable_since = time.monotonic()
    while True:
        now_keys = live_keys(session, prefix)
        if now_keys != keys:
            keys, stable_since = now_keys, time.monotonic()
        if len(keys) >= expect and time.monotonic() - stable_since >= settle_s:
            return sorted(keys)
        if time.monotonic() > deadline:
            if len(keys) >= expect:
                return sorted(keys)
            raise TimeoutError(
                f"{len(keys)} sim worker(s) live under {prefix}/* after {wait_s:.0f} s, expected {expect}: "
                f"{sorted(keys)}"
            )
        time.sleep(0.2)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="find_workers.py", description=__doc__.splitlines()[0])
    parser.add_argument("--connect", nargs="+", default=["tcp/router:7447"], help="Zenoh endpoints")
    parser.add_argument("--prefix", default="dpn/sim", help="key prefix the workers serve under")
    parser.add_argument("--expect", type=int, default=1, help="wait until at least this many are live")
    parser.add_argument("--wait-s", type=float, default=300.0, help="give up after this many seconds")
    parser.add_argument("--settle-s", type=float, default=2.0, help="quiet time after the last new worker")
    args = parser.parse_args(argv)
    if args.expect < 1:
        parser.error("--expect must be at least 1")

    import zenoh

    from metric.zenoh_config import zenoh_config

    with zenoh.open(zenoh_config("peer", connect=args.connect)) as session:
        try:
            keys = wait_for_workers(session, args.prefix, args.expect, args.wait_s, args.settle_s)
        except TimeoutError as exc:
            print(f"find_workers.py: {exc}", file=sys.stderr)
            return 1
    print(" ".join(keys))
    return 0


if __name__ == "__main__":
    sys.exit(main())
