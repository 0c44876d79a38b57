"""Shared by the browser tests of `neuralmls view` (tests/test_view*.py) and the bench:
Debian's chromium driven by Playwright (pip), with software WebGL."""

from neuralmls.view.browser import VIEWPORT, chromium_path, launch, missing  # noqa: F401


class Page:
    """A page of a view with every console error and unhandled rejection collected.

    bypass_csp : Playwright's own evaluate calls are script evaluation, which the view's
        Content-Security-Policy forbids; the tests that read the page's state bypass it
        (one test loads the page under its CSP and checks it reaches 'ready' unaided).
    query : appended to the page's URL (e.g. ``?workers=3``)
    """

    def __init__(self, browser, url, bypass_csp=True, downloads=True, query=""):
        self.context = browser.new_context(bypass_csp=bypass_csp, viewport=VIEWPORT,
                                           accept_downloads=downloads)
        self.page = self.context.new_page()
        self.errors = []
        self.page.on("console", lambda m: self.errors.append(f"console.{m.type}: {m.text}")
                     if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))
        # offline: every request the page makes is to its own server (or data:/blob:)
        self.page.on("request", lambda r: None if r.url.startswith((url, "data:", "blob:"))
                     else self.errors.append(f"request outside the view: {r.url}"))
        self.page.goto(url + query)

    def wait_ready(self, timeout_s=180):
        self.page.wait_for_selector("body.ready, body.failed", state="attached", timeout=timeout_s * 1000)
        assert not self.errors, self.errors
        if self.page.locator("body.failed").count():
            raise AssertionError("the page failed: " + self.page.locator("#note").inner_text())

    def js(self, expression, arg=None):
        return self.page.evaluate(expression, arg)

    def close(self):
        self.context.close()
