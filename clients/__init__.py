"""Clients of the reward service: Python client, reward wrappers, sim workers, SAC."""
