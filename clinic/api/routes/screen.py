"""The therapist's screen: the page at ``/`` and its assets under ``/static/``, served by this
service from the package's ``clinic/static/`` folder (no separate web server, no CDN).

Only files of the known kinds in that folder are served, each with its own content type, an
ETag and ``X-Content-Type-Options: nosniff``. The page names every asset with its content hash
(``/static/screen.js?v=<hash>``), so an asset asked for with the current hash is cached for a
year as immutable, and anything else (the page itself, an asset without or with an old hash)
is revalidated on every load (``no-cache``) — a new release is seen at the next reload, never
a mix of old and new files. The page's Content-Security-Policy admits scripts, styles and
connections from this origin only: nothing on it can reach beyond the service.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, HTTPException, Request
from fastapi import Path as PathParam
from fastapi.responses import Response

__all__ = ["router", "AssetCatalog", "STATIC_DIR", "CONTENT_TYPES", "IMMUTABLE", "REVALIDATE",
           "PAGE_POLICY"]

STATIC_DIR = Path(__file__).resolve().parents[2] / "static"
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml",
                 ".md": "text/plain; charset=utf-8", ".txt": "text/plain; charset=utf-8",
                 "LICENSE": "text/plain; charset=utf-8"}
IMMUTABLE = "public, max-age=31536000, immutable"
REVALIDATE = "no-cache"
PAGE_POLICY = ("default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
               "img-src 'self' data:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
_PLACEHOLDER = re.compile(r"\{\{\s*static:([A-Za-z0-9_./-]+)\s*\}\}")

router = APIRouter(include_in_schema=False)


@dataclass(frozen=True)
class Asset:
    body: bytes
    content_type: str
    version: str  # the first 12 hex digits of the body's SHA-256

    @property
    def etag(self) -> str:
        return f'"{self.version}"'


def _content_type(path: Path) -> str | None:
    return CONTENT_TYPES.get(path.suffix) or CONTENT_TYPES.get(path.name if not path.suffix else "")


class AssetCatalog:
    """Every servable file under ``root`` by its path relative to it, and the page with its
    asset references resolved (``{{ static:screen.js }}`` -> ``/static/screen.js?v=<hash>``)."""

    def __init__(self, root: Path) -> None:
        self.assets: dict[str, Asset] = {}
        for path in sorted(root.rglob("*")):
            content_type = _content_type(path) if path.is_file() else None
            if content_type is not None:
                body = path.read_bytes()
                self.assets[path.relative_to(root).as_posix()] = Asset(
                    body, content_type, hashlib.sha256(body).hexdigest()[:12])
        template = self.assets.get("index.html")
        if template is None:
            raise FileNotFoundError(f"the screen's page {root / 'index.html'} is missing")
        page = _PLACEHOLDER.sub(lambda m: self.url(m.group(1)), template.body.decode())
        body = page.encode()
        self.page = Asset(body, template.content_type, hashlib.sha256(body).hexdigest()[:12])

    def url(self, name: str) -> str:
        """The versioned URL of asset ``name``; raises KeyError naming it if there is none."""
        if name not in self.assets:
            raise KeyError(f"the page refers to a missing asset {name!r}")
        return f"/static/{name}?v={self.assets[name].version}"


@lru_cache(maxsize=1)
def catalog() -> AssetCatalog:
    return AssetCatalog(STATIC_DIR)


def _send(request: Request, asset: Asset, cache_control: str, **headers: str) -> Response:
    common = {"ETag": asset.etag, "Cache-Control": cache_control,
              "X-Content-Type-Options": "nosniff", **headers}
    if request.headers.get("if-none-match") == asset.etag:
        return Response(status_code=304, headers=common)
    return Response(asset.body, media_type=asset.content_type, headers=common)


@router.get("/", summary="The therapist's screen")
def page(request: Request) -> Response:
    return _send(request, catalog().page, REVALIDATE, **{
        "Content-Security-Policy": PAGE_POLICY, "Referrer-Policy": "no-referrer",
        "X-Frame-Options": "DENY"})


@router.get("/static/{name:path}", summary="An asset of the therapist's screen")
def asset(name: Annotated[str, PathParam(max_length=200)], request: Request,
          v: str | None = None) -> Response:
    found = catalog().assets.get(name)
    if found is None or name == "index.html":
        raise HTTPException(404, f"no asset {name!r} (the screen's assets are listed in its page)")
    return _send(request, found, IMMUTABLE if v == found.version else REVALIDATE)
