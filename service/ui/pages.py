"""The /ui routes: one HTML page per view, the package's static assets, and the headers that lock
them down. The pages carry no data of their own beyond the server's settings: their scripts read
everything from the /v1 API (and /metrics), with the caller's own credentials, like any client."""

from __future__ import annotations

import html
from functools import cache
from importlib import resources
from string import Template

from fastapi import APIRouter, FastAPI
from fastapi.responses import HTMLResponse, RedirectResponse
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.deps import ServiceDep
from service.echo import echo
from service.errors import ServiceError

PREFIX = "/ui"
# script-src 'self' and no 'unsafe-inline' anywhere: text from a goal id or a manifest can never run
# as script or style. data: images are the goal thumbnails (base64 PNGs from /v1/goals/{id}), blob:
# an uploaded file's preview. Nothing may be fetched from, framed by or submitted to another origin.
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "connect-src 'self'; form-action 'self'; frame-ancestors 'none'; base-uri 'none'"
)
HEADERS = [
    (b"content-security-policy", CSP.encode()),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"cache-control", b"no-store"),
]
PAGES = {
    "models": "Models",
    "goals": "Goals",
    "load": "Load",
    "inspect": "Inspect",
}

router = APIRouter(prefix=PREFIX, include_in_schema=False)


class ConsoleHeaders:
    """Adds the CSP (and friends) to every response under /ui, its 404s included."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "") if scope["type"] == "http" else ""
        if not (path == PREFIX or path.startswith(PREFIX + "/")):
            await self.app(scope, receive, send)
            return

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), *HEADERS]
            await send(message)

        await self.app(scope, receive, with_headers)


@cache
def template(name: str) -> Template:
    return Template((resources.files("service.ui") / "templates" / name).read_text(encoding="utf-8"))


def render(page: str, service: ServiceDep) -> str:
    settings = service.settings
    current = ' aria-current="page"'
    nav = "".join(
        f'<a href="{PREFIX}/{key}"{current if key == page else ""}>{title}</a>'
        for key, title in PAGES.items()
    )
    goal_writes = "goal writes need it too" if settings.admin_goal_writes else "goal writes are open"
    admin = (
        f"Admin calls (activation, rollback) need the server's token; {goal_writes}"
        if settings.admin_token is not None
        else f"Admin calls are refused: the server has no DPN_ADMIN_TOKEN; {goal_writes}"
    )
    # Settings reach the scripts as data- attributes, escaped: no inline script, no JSON island.
    data = {
        "page": page,
        "goal-writes-admin": "1" if settings.admin_goal_writes else "0",
        "inspect-data": "1" if settings.inspect_data is not None else "0",
        "max-batch": str(settings.max_batch),
    }
    attributes = " ".join(f'data-{k}="{html.escape(v)}"' for k, v in data.items())
    return template("layout.html").substitute(
        title=PAGES[page],
        nav=nav,
        admin=html.escape(admin),
        attributes=attributes,
        body=template(f"{page}.html").substitute(),
        page=page,
    )


@router.get("", response_class=RedirectResponse)
async def index() -> RedirectResponse:
    return RedirectResponse(f"{PREFIX}/models", status_code=307)


@router.get("/{page}", response_class=HTMLResponse)
async def console_page(page: str, service: ServiceDep) -> HTMLResponse:
    if page not in PAGES:
        raise ServiceError(404, f"no console page {echo(page)}; the pages are {', '.join(PAGES)}")
    return HTMLResponse(render(page, service))


def mount_console(app: FastAPI) -> None:
    """The console's routes, its assets at /ui/static, and its headers, on `app`."""
    static = StaticFiles(directory=str(resources.files("service.ui") / "static"))
    app.mount(f"{PREFIX}/static", static, name="ui-static")
    app.include_router(router)
    app.add_middleware(ConsoleHeaders)
