"""/docs (Swagger UI) and /redoc (ReDoc) render every operation of /openapi.json in a headless Chromium that
cannot reach any host but 127.0.0.1, and load nothing from anywhere but the service.

The browser tests check what the page shows, not its asset list: a viewer too old for the document's OpenAPI
version loads all its assets and then shows "Unable to render this definition".
Where Chromium is missing they are skipped, saying so (``.ci/run`` installs it).
"""

from __future__ import annotations

import json
import re

import httpx
import pytest

from service.docs_pages import CONTENT_SECURITY_POLICY
from tests.demo.browser import EXTERNAL, Browser, needs_chromium

# Collects the page's content-security-policy violations, installed before the page's own scripts run.
RECORD_VIOLATIONS = """window.__violations = [];
document.addEventListener("securitypolicyviolation",
    e => window.__violations.push([e.violatedDirective, e.blockedURI]));"""
# Per page: the element of one rendered operation, and the [method, path] it shows.
PAGES = {
    "/docs": (".opblock", """block => [block.querySelector(".opblock-summary-method").textContent,
                                      block.querySelector("[data-path]").dataset.path]"""),
    "/redoc": (".http-verb", "verb => [verb.textContent, verb.nextElementSibling.textContent]"),
}


@pytest.fixture(scope="module")
def operations(live) -> list[list[str]]:
    """``[method, path]`` of every operation /openapi.json describes, sorted."""
    doc = httpx.get(live.url + "/openapi.json", timeout=30).json()
    return sorted([method, path] for path, ops in doc["paths"].items() for method in ops)


@pytest.mark.parametrize("page", sorted(PAGES))
def test_doc_pages_load_only_local_assets(live, page):
    r = httpx.get(live.url + page, timeout=30)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert r.headers["content-security-policy"] == CONTENT_SECURITY_POLICY
    assert not EXTERNAL.search(r.text), EXTERNAL.search(r.text)
    assets = re.findall(r"""(?:src|href|spec-url)=["'](/[^"']+)["']""", r.text)
    assert any(a.endswith(".js") for a in assets), assets
    for asset in assets:
        assert httpx.get(live.url + asset, timeout=30).status_code == 200, asset


def rendered_operations(browser: Browser, url: str, expected: int, element: str, shows: str) -> list[list[str]]:
    """``[method, path]`` of the operations the page at ``url`` shows, sorted, once it shows ``expected``:
    each is an ``element`` (a CSS selector), and the JavaScript function ``shows`` reads its method and path."""
    browser.navigate(url)
    try:
        browser.wait_for(f"document.querySelectorAll({element!r}).length >= {expected}", timeout_s=60)
    except TimeoutError:
        body = browser.evaluate("document.body.innerText") or ""
        pytest.fail(f"{url} did not render {expected} operations; it shows: {body[:600]!r}")
    found = browser.evaluate(f"JSON.stringify([...document.querySelectorAll({element!r})].map({shows}))")
    return sorted([method.strip().lower(), path.strip()] for method, path in json.loads(found))


@needs_chromium
@pytest.mark.parametrize("page", sorted(PAGES))
def test_doc_page_renders_every_operation_offline(live, operations, page, tmp_path):
    with Browser.launch(tmp_path / "profile", offline=True) as browser:
        browser.before_each_page(RECORD_VIOLATIONS)
        shown = rendered_operations(browser, live.url + page, len(operations), *PAGES[page])
        assert shown == operations
        requested = json.loads(browser.evaluate(
            "JSON.stringify(performance.getEntriesByType('resource').map(entry => entry.name))"))
        blocked = json.loads(browser.evaluate("JSON.stringify(window.__violations)"))
        # The policy may stop a decoration from elsewhere (ReDoc's vendor logo), never what the viewer runs on;
        # whatever it stops is never fetched, and everything else comes from the service.
        assert all(directive == "img-src" for directive, _ in blocked), blocked
        elsewhere = {url for url in requested if not url.startswith(live.url + "/")}
        assert elsewhere <= {url for _, url in blocked}, (requested, blocked)
