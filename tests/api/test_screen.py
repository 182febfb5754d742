"""The therapist's screen as the service serves it: the page and its assets (types, cache
headers, nothing from beyond the service, the vendored library as recorded)."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from clinic.api.routes.screen import IMMUTABLE, REVALIDATE, STATIC_DIR

TYPES = {".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8"}


def _references(page: str) -> list[str]:
    return re.findall(r'(?:src|href)="([^"]+)"', page)


def test_the_page_is_at_the_root_and_revalidated(api):
    r = api.client.get("/")
    assert r.status_code == 200
    assert r.headers["content-type"] == "text/html; charset=utf-8"
    assert r.headers["cache-control"] == REVALIDATE and r.headers["etag"]
    assert r.headers["x-content-type-options"] == "nosniff"
    policy = r.headers["content-security-policy"]
    for directive in ("default-src 'none'", "script-src 'self'", "connect-src 'self'",
                      "style-src 'self'", "frame-ancestors 'none'"):
        assert directive in policy
    assert "{{" not in r.text  # every asset reference resolved
    again = api.client.get("/", headers={"If-None-Match": r.headers["etag"]})
    assert again.status_code == 304 and again.content == b""


def test_every_asset_the_page_names_is_served_with_its_type_and_cached_immutably(api):
    page = api.client.get("/").text
    refs = [u for u in _references(page) if u != "data:,"]
    assert {u.split("?")[0] for u in refs} == {
        "/static/screen.js", "/static/plots.js", "/static/screen.css",
        "/static/vendor/uplot/uPlot.iife.min.js",
        "/static/vendor/uplot/uPlot.min.css"}
    for url in refs:
        assert url.startswith("/static/") and "?v=" in url, url  # same origin, versioned
        r = api.client.get(url)
        assert r.status_code == 200, url
        assert r.headers["content-type"] == TYPES[Path(url.split("?")[0]).suffix], url
        assert r.headers["cache-control"] == IMMUTABLE, url
        assert r.headers["x-content-type-options"] == "nosniff"
        version = url.split("?v=")[1]
        assert version == hashlib.sha256(r.content).hexdigest()[:12]
        # without the current hash (an old page, a hand-typed URL) it is revalidated
        stale = api.client.get(url.split("?")[0] + "?v=000000000000")
        assert stale.headers["cache-control"] == REVALIDATE
        assert api.client.get(url, headers={"If-None-Match": r.headers["etag"]}).status_code == 304


def test_the_licence_is_served_and_unknown_assets_are_404(api):
    r = api.client.get("/static/vendor/uplot/LICENSE")
    assert r.status_code == 200 and r.headers["content-type"] == "text/plain; charset=utf-8"
    assert "MIT License" in r.text and "Leon Sorokin" in r.text
    for name in ("nope.js", "index.html", "vendor/uplot/VENDORED.md.bak", "%2e%2e/app.py"):
        r = api.client.get(f"/static/{name}")
        assert r.status_code == 404, name
        assert r.json()["detail"].startswith("no asset"), name
    assert api.client.get("/static/../app.py").status_code == 404  # (the client drops the ..)


def test_the_page_and_its_scripts_fetch_nothing_beyond_the_service():
    """No CDN, no web font, no absolute URL that a browser would load: the page references
    only /static/ and data:; the scripts open no other origin (the strings http(s):// in the
    vendored library are its banner comment and the SVG namespace, never fetched)."""
    page = (STATIC_DIR / "index.html").read_text()
    assert all(u.startswith("{{") or u == "data:," for u in _references(page))
    own = "".join((STATIC_DIR / name).read_text() for name in ("screen.js", "plots.js", "screen.css"))
    assert "http://" not in own and "https://" not in own and "@import" not in own
    vendored = (STATIC_DIR / "vendor/uplot/uPlot.iife.min.js").read_text()
    assert set(re.findall(r"https?://[^\s\"')]+", vendored)) <= {
        "https://github.com/leeoniya/uPlot", "http://www.w3.org/2000/svg"}


def test_the_vendored_files_are_the_recorded_release():
    record = (STATIC_DIR / "vendor/uplot/VENDORED.md").read_text()
    assert "1.6.32" in record and "registry.npmjs.org/uplot/-/uplot-1.6.32.tgz" in record
    rows = re.findall(r"\| `([^`]+)` \| `[^`]+` \| `([0-9a-f]{64})` \|", record)
    assert {name for name, _ in rows} == {"uPlot.iife.min.js", "uPlot.min.css", "LICENSE"}
    for name, digest in rows:
        assert hashlib.sha256((STATIC_DIR / "vendor/uplot" / name).read_bytes()).hexdigest() == digest


def test_the_page_is_no_api_operation(api):
    paths = api.client.get("/openapi.json").json()["paths"]
    assert "/" not in paths and not any(p.startswith("/static") for p in paths)
    assert "/devices/{device_id}/telemetry/tickets" in paths
