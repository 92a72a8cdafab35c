"""Subcommands of the simulation part."""

COMMANDS = {
    "collect": ("sim.collect", "collect random-interaction episodes into a dataset folder"),
}
