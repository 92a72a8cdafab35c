"""The HTTP API: one router per resource, mounted under /v1 by service.app."""
