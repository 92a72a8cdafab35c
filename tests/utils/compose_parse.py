"""Reading docker-compose.yml as Compose would: interpolation, `sh -c` scripts, mounts and ports."""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any, NamedTuple

import yaml

VARIABLE = re.compile(r"\$\$|\$\{(\w+)(?::?-([^}]*))?\}|\$(\w+)")
OPERATORS = {";", "&&", "||", "|", "(", ")", ";;", "&"}
# Shell words that may open a simple command without being the program it runs.
PREFIXES = {"exec", "then", "else", "do", "if", "while", "!", "{"}


class Invocation(NamedTuple):
    """One program run by a service: `dpn <cmd> ...` or `python <script> ...`."""

    service: str
    program: str  # "dpn" or the script's path
    args: tuple[str, ...]  # after `dpn` (starting with the subcommand) or after the script

    @property
    def command(self) -> str:
        return self.args[0] if self.program == "dpn" else self.program

    def flag(self, name: str) -> str | None:
        """The value of `--name VALUE` (the last one, as argparse keeps), or None."""
        value = None
        for i, token in enumerate(self.args):
            if token == name and i + 1 < len(self.args):
                value = self.args[i + 1]
            elif token.startswith(name + "="):
                value = token.split("=", 1)[1]
        return value

    def flags(self) -> list[str]:
        return [t.split("=", 1)[0] for t in self.args if t.startswith("--")]


class Mount(NamedTuple):
    source: str
    target: str
    read_only: bool

    @property
    def named(self) -> bool:
        return not self.source.startswith((".", "/", "~"))


def interpolate(value: Any) -> Any:
    """Compose's variable substitution with every variable unset: ${X:-default} -> default, $$ -> $."""
    if isinstance(value, str):

        def sub(match: re.Match[str]) -> str:
            if match.group(0) == "$$":
                return "$"
            return match.group(2) or ""

        return VARIABLE.sub(sub, value)
    if isinstance(value, list):
        return [interpolate(v) for v in value]
    if isinstance(value, dict):
        return {k: interpolate(v) for k, v in value.items()}
    return value


def load(path: Path) -> dict[str, Any]:
    with open(path) as f:
        document = yaml.safe_load(f)
    assert isinstance(document, dict), f"{path}: not a YAML mapping"
    interpolated: dict[str, Any] = interpolate(document)
    return interpolated


def _simple_commands(line: str) -> list[list[str]]:
    lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    lexer.commenters = "#"
    commands: list[list[str]] = [[]]
    for token in lexer:
        if token in OPERATORS:
            commands.append([])
        else:
            commands[-1].append(token)
    return [c for c in commands if c]


def invocations(service: str, command: Any) -> list[Invocation]:
    """The dpn commands and python scripts a service's `command` runs (list form or `sh -c` script)."""
    if isinstance(command, str):
        command = shlex.split(command)
    if (
        command
        and command[0] in ("sh", "bash")
        and len(command) >= 3
        and command[1].lstrip("-").endswith("c")
    ):
        lines = command[2].splitlines()
    else:
        lines = [shlex.join(command)]
    found = []
    for line in lines:
        for words in _simple_commands(line):
            while words and (words[0] in PREFIXES or re.fullmatch(r"\w+=\S*", words[0])):
                words = words[1:]
            if len(words) >= 2 and words[0] == "dpn":
                found.append(Invocation(service, "dpn", tuple(words[1:])))
            elif len(words) >= 2 and words[0] in ("python", "python3") and words[1].endswith(".py"):
                found.append(Invocation(service, words[1], tuple(words[2:])))
    return found


def mounts(service: dict[str, Any]) -> list[Mount]:
    out = []
    for entry in service.get("volumes", []):
        assert isinstance(entry, str), f"use the short volume syntax SOURCE:TARGET[:ro], got {entry!r}"
        parts = entry.split(":")
        assert len(parts) in (2, 3), f"volume {entry!r} is not SOURCE:TARGET[:MODE]"
        out.append(Mount(parts[0], parts[1], len(parts) == 3 and "ro" in parts[2].split(",")))
    return out


def mount_for(service: dict[str, Any], path: str) -> Mount | None:
    """The mount that holds `path` inside the container (the deepest one), or None."""
    holders = [m for m in mounts(service) if path == m.target or path.startswith(m.target.rstrip("/") + "/")]
    return max(holders, key=lambda m: len(m.target), default=None)


def container_ports(service: dict[str, Any]) -> list[int]:
    """Container side of each `ports` entry ([IP:]HOST:CONTAINER[/proto])."""
    return [int(str(entry).split("/")[0].rsplit(":", 1)[-1]) for entry in service.get("ports", [])]
