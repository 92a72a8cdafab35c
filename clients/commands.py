"""Subcommands of the clients part (see dpn/cli.py)."""

COMMANDS = {
    "sim-worker": ("clients.sim_worker", "serve environments (reset/step, service rewards) over Zenoh"),
    "rl": ("clients.sac", "train SAC with rewards from the reward service; log the true goal distance"),
}
