"""The ops console at /ui: server-rendered pages and plain JavaScript on top of the /v1 JSON API.

Every asset is served from this package (no CDN, no build step: the console works offline), and
every /ui response carries a content-security-policy that runs only the package's own scripts.
"""

from service.ui.pages import mount_console

__all__ = ["mount_console"]
