"""Helpers the test folders share (a real service, clients, replicas, compose), imported as tests.utils.<name>."""
