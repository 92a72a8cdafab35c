"""Entry points of dpn-reward: the `dpn` command line and the end-to-end demo."""
