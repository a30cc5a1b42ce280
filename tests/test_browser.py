"""In a real browser: headless Chromium (Debian's ``chromium``, driven by Playwright) against a live
server.  ``/docs`` lists the API's operations (Swagger UI 5 reads the OpenAPI 3.1 document), and
``/playground`` runs the double integrator from a deep link, shows a certified bound and draws it.
Every request the pages make goes to the service itself (none to another host)."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest

from service.testing.servers import LiveServer

playwright = pytest.importorskip("playwright.sync_api", reason="the test extra's playwright is not installed")

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
pytestmark = [pytest.mark.slow, pytest.mark.skipif(not Path(CHROMIUM).exists(),
                                reason="no Chromium here (Debian: apt-get install chromium; .ci/run installs it)")]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(tmp_path_factory.mktemp("browser"), workers=2) as s:
        yield s


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with playwright.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


class Visit:
    """A page in a fresh context that records every request and answers none outside the service."""

    def __init__(self, browser: Any, server: LiveServer) -> None:
        self.origin = urlsplit(server.url).netloc
        self.context = browser.new_context(viewport={"width": 1280, "height": 900})
        self.requests: list[str] = []
        self.failed: list[str] = []
        self.errors: list[str] = []
        self.context.route("**/*", self._route)
        self.page = self.context.new_page()
        self.page.on("pageerror", lambda exc: self.errors.append(str(exc)))
        self.page.on("response", lambda r: self.failed.append(f"{r.status} {r.url}") if r.status >= 400 else None)

    def _route(self, route: Any) -> None:
        url = route.request.url
        self.requests.append(url)
        if urlsplit(url).netloc == self.origin or url.startswith("data:"):
            route.continue_()
        else:
            route.abort()

    def foreign(self) -> list[str]:
        return [u for u in self.requests if urlsplit(u).netloc != self.origin and not u.startswith("data:")]

    def close(self) -> None:
        self.context.close()


@pytest.fixture
def visit(browser: Any, server: LiveServer) -> Iterator[Visit]:
    v = Visit(browser, server)
    yield v
    v.close()


def test_docs_lists_the_operations(visit: Visit, server: LiveServer, tmp_path: Path) -> None:
    visit.page.goto(server.url + "/docs")
    visit.page.wait_for_selector(".opblock", timeout=30_000)
    ops = visit.page.locator(".opblock-summary-path").all_inner_texts()
    paths = {p.replace("\u200b", "").strip() for p in ops}
    assert {"/v1/underapprox", "/v1/jobs", "/v1/reach_sets"} <= paths, paths
    assert "valid version field" not in visit.page.content()
    visit.page.screenshot(path=str(tmp_path / "docs.png"))
    assert not visit.foreign(), visit.foreign()
    assert not visit.failed and not visit.errors, (visit.failed, visit.errors)


def _painted(page: Any, selector: str, reddish: bool = False) -> int:
    """How many pixels of the canvas are drawn on (``reddish``: of the DP heatmap's or failed runs' hues)."""
    return int(page.evaluate("""([sel, reddish]) => {
        const c = document.querySelector(sel);
        const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
        let k = 0;
        for (let i = 0; i < d.length; i += 4) {
            if (d[i + 3] > 0 && (!reddish || d[i] - d[i + 1] > 60)) k++;
        }
        return k;
    }""", [selector, reddish]))


def _assets(page: Any) -> list[str]:
    return list(page.evaluate("""() => [...document.querySelectorAll("[src], link[href]")]
        .map((e) => e.getAttribute("src") || e.getAttribute("href"))"""))


READY = "document.body.dataset.state === 'ready'"
SCREENSHOT = os.environ.get("PLAYGROUND_SCREENSHOT")
"""Where to copy the playground's screenshot too (docs/images/playground.png is made this way)."""


def test_playground_deep_link_runs_and_draws(visit: Visit, server: LiveServer, tmp_path: Path) -> None:
    page = visit.page
    response = page.goto(server.url + "/playground?example=double_integrator&run=1")
    assert response is not None and response.headers["content-type"].startswith("text/html")
    page.wait_for_function("document.querySelector('#lower-bound').textContent !== ''", timeout=60_000)
    page.wait_for_function(READY, timeout=60_000)
    bound = float(page.inner_text("#lower-bound"))
    assert 0.0 < bound < 1.0
    estimate = float(page.inner_text("#estimate"))
    assert bound <= estimate
    assert page.inner_text("#status").startswith("optimal")
    runs = page.inner_text("#runs")
    assert " of 300 safe" in runs, runs
    assert _painted(page, "#plot") > 20_000 and _painted(page, "#inputs") > 1_000
    assert page.inner_text("#error") == ""
    page.select_option("#reach-method", "chance")     # a reach set with Boole's bound: quick
    page.click("#reach")
    page.wait_for_function("document.querySelector('#reach-info').textContent !== ''", timeout=90_000)
    page.wait_for_function(READY, timeout=10_000)
    assert page.inner_text("#reach-info").startswith("ok: 24 certified vertices"), page.inner_text("#reach-info")
    assert page.inner_text("#error") == ""
    page.screenshot(path=str(tmp_path / "playground.png"), full_page=True)
    if SCREENSHOT:
        shutil.copy(tmp_path / "playground.png", SCREENSHOT)
    assets = _assets(page)
    assert {"/static/playground/playground.js", "/static/playground/playground.css"} <= set(assets)
    for asset in assets:             # every script, style and icon is the service's own
        assert asset.startswith("/") and visit.context.request.get(server.url + asset).ok, asset
    assert not visit.foreign(), visit.foreign()
    assert not visit.failed and not visit.errors, (visit.failed, visit.errors)


def test_playground_shows_the_dp_value_and_the_apis_errors(visit: Visit, server: LiveServer) -> None:
    page = visit.page
    page.goto(server.url + "/playground?example=double_integrator")
    page.wait_for_function(READY, timeout=60_000)
    assert _painted(page, "#plot", reddish=True) < 1_000     # the x0 marker only
    page.select_option("#method", "dp")
    page.click("#run")
    page.wait_for_function("document.querySelector('#status').textContent !== ''", timeout=60_000)
    page.wait_for_function(READY, timeout=10_000)
    assert page.inner_text("#lower-bound") == ""             # a DP grid value is not a certified bound
    assert 0.3 < float(page.inner_text("#estimate").split()[0]) < 0.7
    assert _painted(page, "#plot", reddish=True) > 50_000    # the heatmap covers much of the safe set
    request = json.loads(page.input_value("#request"))
    request["horizon"] = 0
    page.click("summary")
    page.fill("#request", json.dumps(request))
    page.click("#apply")
    page.select_option("#method", "ftbu")
    page.click("#run")
    page.wait_for_function("document.querySelector('#error').textContent !== ''", timeout=30_000)
    error = page.inner_text("#error")
    assert error.startswith("422 validation_error") and "horizon" in error, error
    assert page.inner_text("#lower-bound") == ""
    assert not visit.foreign() and not visit.errors, (visit.foreign(), visit.errors)


def test_playground_cancels_a_long_job(visit: Visit, server: LiveServer) -> None:
    page = visit.page
    page.goto(server.url + "/playground?example=chain&method=affine&run=1")     # 40 states: seconds of work
    page.wait_for_selector("#cancel", state="visible", timeout=30_000)
    page.click("#cancel")
    page.wait_for_function("document.querySelector('#error').textContent !== ''", timeout=60_000)
    assert page.inner_text("#error").startswith("cancelled"), page.inner_text("#error")
    assert page.inner_text("#lower-bound") == "" and page.locator("#progress-row").is_hidden()
