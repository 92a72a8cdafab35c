"""Tests of the sim part shared by every env (the per-env ones are tests/test_<env>.py)."""
