"""Subcommands of the service part, discovered by dpn/cli.py."""

COMMANDS = {
    "serve": ("service.serve", "serve /embed and /reward over HTTP and Zenoh from a model repository")
}
