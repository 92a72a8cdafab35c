"""Subcommands that span several parts."""

COMMANDS = {
    "demo": ("dpn.demo", "run the main job end to end on small embedded defaults"),
}
