"""The error the client raises for an error answer of the server."""

from __future__ import annotations


class BodycapError(Exception):
    """An error answer: HTTP ``status``, the server's snake_case ``error`` code and its ``message``."""

    def __init__(self, status: int, error: str, message: str):
        super().__init__(f"{status} {error}: {message}")
        self.status = status
        self.error = error
        self.message = message

    @classmethod
    def from_response(cls, status: int, body: bytes | str) -> "BodycapError":
        import json

        try:
            doc = json.loads(body)
            return cls(status, str(doc.get("error", "http_error")), str(doc.get("message", "")))
        except (ValueError, AttributeError):
            text = body.decode("utf-8", "replace") if isinstance(body, bytes) else str(body)
            return cls(status, "http_error", text[:500])
