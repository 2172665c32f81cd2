"""The documentation pages, ``/docs`` (Swagger UI) and ``/redoc`` (ReDoc), rendered from ``/openapi.json``.

Their scripts and styles come from the pinned ``fastapi-offline`` package instead of a CDN, so both pages work
with no internet access. A content security policy keeps them to what the service itself serves: ReDoc's
sidebar would otherwise fetch its vendor's logo from the internet.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi_offline import FastAPIOffline
from starlette.types import ASGIApp, Message, Receive, Scope, Send

DOCS_ASSETS = "/docs/assets"  # Swagger UI's and ReDoc's scripts, styles and icon
DOC_PAGES = frozenset({"/docs", "/redoc"})
# Inline scripts and styles: the pages start the viewers inline, and both inject their styles at run time.
# blob: workers: ReDoc runs its search index in one.
CONTENT_SECURITY_POLICY = ("default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
                           "img-src 'self' data:; font-src 'self' data:; worker-src 'self' blob:")


def docs_app(**fastapi_kwargs: Any) -> FastAPI:
    """A FastAPI app (given these arguments) that serves ``/docs`` and ``/redoc`` offline.

    Swagger UI's validator badge is off: it is an image from swagger.io that checks the document online.
    """
    return FastAPIOffline(docs_url="/docs", redoc_url="/redoc", static_url=DOCS_ASSETS,
                          swagger_ui_parameters={"validatorUrl": None}, **fastapi_kwargs)


class DocsPolicyMiddleware:
    """Adds ``CONTENT_SECURITY_POLICY`` to the responses of the documentation pages."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") not in DOC_PAGES:
            await self.app(scope, receive, send)
            return

        async def send_with_policy(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [*message.get("headers", []),
                           (b"content-security-policy", CONTENT_SECURITY_POLICY.encode("ascii"))]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_policy)
