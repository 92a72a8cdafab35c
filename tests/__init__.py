"""The test suite; shared helpers live in tests.utils."""
