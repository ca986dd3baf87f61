"""Optional API keys: with ``LIPSDF_API_KEYS`` set, every endpoint but /healthz needs a bearer key.

``Authorization: Bearer <key>`` is compared in constant time against every
configured key (so the answer's timing tells nothing about which key or how
much of it matched). Any failure is the same 401, and neither the keys nor
the presented credential are ever logged. /metrics is open too when
``LIPSDF_METRICS_PUBLIC=true``.
"""

from __future__ import annotations

import hmac

from starlette.requests import Request
from starlette.types import ASGIApp, Receive, Scope, Send

from .errors import error_response

ALWAYS_PUBLIC = frozenset({"/healthz"})
METRICS_PATH = "/metrics"
UNAUTHORIZED_MESSAGE = "a valid API key is required (Authorization: Bearer <key>)"


def parse_api_keys(text: str) -> tuple[bytes, ...]:
    """The keys of a comma-separated list (blanks around and empty entries ignored)."""
    return tuple(key.strip().encode() for key in text.split(",") if key.strip())


def bearer_token(scope: Scope) -> bytes | None:
    for name, value in scope.get("headers", ()):
        if name == b"authorization":
            scheme, _, token = value.partition(b" ")
            return token.strip() if scheme.lower() == b"bearer" and token.strip() else None
    return None


def key_matches(token: bytes, keys: tuple[bytes, ...]) -> bool:
    """Constant-time membership: every key is compared, whatever matched first."""
    matched = False
    for key in keys:
        matched |= hmac.compare_digest(token, key)
    return matched


class APIKeyMiddleware:
    """Refuse requests without a valid key with 401, before any route (or body read) runs."""

    def __init__(self, app: ASGIApp, keys: tuple[bytes, ...], metrics_public: bool = False):
        self.app = app
        self.keys = keys
        self.public = ALWAYS_PUBLIC | ({METRICS_PATH} if metrics_public else frozenset())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not self.keys or scope["path"] in self.public:
            await self.app(scope, receive, send)
            return
        token = bearer_token(scope)
        if token is not None and key_matches(token, self.keys):
            await self.app(scope, receive, send)
            return
        response = error_response(401, "unauthorized", UNAUTHORIZED_MESSAGE,
                                  headers={"WWW-Authenticate": "Bearer"}, request=Request(scope))
        await response(scope, receive, send)
