"""`echo(value)`: a client's value as an error message quotes it, cut short.

Errors name what was wrong, but a message that repeats a 10 MB goal id or model name twice is a 20 MB
reply the client did nothing to deserve (and a log line nobody can read)."""

from __future__ import annotations

ECHO_LIMIT = 100


def echo(value: object, limit: int = ECHO_LIMIT) -> str:
    """`repr(value)`, or its first `limit` characters and the length of the whole."""
    text = repr(value)
    if len(text) <= limit:
        return text
    size = len(value) if isinstance(value, str | bytes) else len(text)
    return f"{text[:limit]}... ({size} characters)"
