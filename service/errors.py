"""The one error type the service's front ends turn into a 4xx/5xx reply (or a Zenoh reply_err)."""

from __future__ import annotations


class ServiceError(Exception):
    """A request that cannot be answered; `status` is the HTTP status, `detail` names the problem."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
