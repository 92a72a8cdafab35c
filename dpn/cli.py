"""The `dpn` command: a thin dispatcher over the subcommands that each part declares.

Each part lists its subcommands in `<part>/commands.py` as `COMMANDS = {name: (module, summary)}`;
the module is imported only when its subcommand runs, so `dpn --help` stays fast and a part's
heavy imports (torch, mujoco, zenoh) never load for another part's command.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

PARTS = ("sim", "trainer", "service", "clients", "dpn")


def registry() -> dict[str, tuple[str, str]]:
    """Subcommand name -> (module with a `main(argv)`, one-line summary), gathered from every part."""
    commands: dict[str, tuple[str, str]] = {}
    for part in PARTS:
        try:
            module = importlib.import_module(f"{part}.commands")
        except ModuleNotFoundError as exc:
            if exc.name != f"{part}.commands":
                raise
            continue
        commands.update(module.COMMANDS)
    return dict(sorted(commands.items()))


def _parser(commands: dict[str, tuple[str, str]]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dpn",
        description="Learned goal-image rewards for RL (Distributional Planning Networks).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="subcommands:\n"
        + "\n".join(f"  {name:<14}{summary}" for name, (_, summary) in commands.items())
        + "\n\nRun `dpn <subcommand> --help` for its options.",
    )
    parser.add_argument(
        "command", choices=list(commands), metavar="<subcommand>", help="one of the subcommands below"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    commands = registry()
    if not args or args[0] in ("-h", "--help"):
        _parser(commands).print_help()
        return 0
    if args[0] not in commands:
        _parser(commands).parse_args(args[:1])  # prints the usage error and exits 2
    module_name, _ = commands[args[0]]
    module = importlib.import_module(module_name)
    result = module.main(args[1:])
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())
