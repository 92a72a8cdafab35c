"""The shared core every part stands on: encoder architectures, the reward formula, and the
checkpoint (model repository) and wire formats. It imports no other part of dpn-reward."""
