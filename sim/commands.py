"""Subcommands of the simulation part."""

COMMANDS = {
    "collect": ("sim.collect", "collect random-interaction episodes into a dataset folder"),
    "import": (
        "sim.importer",
        "turn a folder of episodes recorded elsewhere (videos + actions) into a dataset",
    ),
}
