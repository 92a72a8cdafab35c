"""Subcommands that span several parts."""

COMMANDS = {
    "demo": ("dpn.demo", "run the main job end to end on small embedded defaults"),
    "experiment": (
        "dpn.experiment",
        "collect, train every method, serve them, run SAC on served rewards, report true distances",
    ),
}
