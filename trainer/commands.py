"""Subcommands of the trainer part."""

COMMANDS = {
    "train": (
        "trainer.train",
        "train a goal metric (dpn, inverse, vae, pixel, temporal) and export its encoder",
    ),
    "eval-metric": (
        "trainer.evaluate",
        "Spearman of each metric's distance against true distance, table and plot",
    ),
}
