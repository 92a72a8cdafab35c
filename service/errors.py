"""The one error type the service's front ends turn into a 4xx/5xx reply (or a Zenoh reply_err)."""

from __future__ import annotations

from typing import Any


class ServiceError(Exception):
    """A request that cannot be answered; `status` is the HTTP status, `detail` names the problem.

    `fields` are extra JSON fields of the error body a client can act on (e.g. `max_batch` on a 413
    for too many images, so the client can split the batch without parsing `detail`).
    """

    def __init__(self, status: int, detail: str, fields: dict[str, Any] | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.fields = fields or {}

    def body(self) -> dict[str, Any]:
        return {**self.fields, "detail": self.detail}
