"""Subcommands that span several parts."""

COMMANDS = {
    "demo": ("dpn.demo", "run the main job end to end on small embedded defaults"),
    "experiment": (
        "dpn.experiment",
        "collect, train every method, serve them, run SAC on served rewards, report true distances",
    ),
    "zenoh-router": ("dpn.zenoh_router", "a Zenoh router for tests and offline installs (no zenoh image)"),
}
