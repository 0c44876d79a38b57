"""Debian's chromium driven by Playwright (pip), with software WebGL: what the browser
tests of ``neuralmls view`` and its bench section use. Playwright's own browser download is
never used (``executable_path`` is the system's chromium)."""

import shutil

CHROMIUM_ARGS = ("--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--ignore-gpu-blocklist",
                 "--no-sandbox")
VIEWPORT = {"width": 1100, "height": 700}


def chromium_path():
    """Path of the chromium executable, or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def missing():
    """Why a browser cannot be driven here (one line), or None."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install playwright)"
    if chromium_path() is None:
        return "chromium is not installed (make chromium: apt-get install -y chromium)"
    return None


def launch(pw):
    """A headless chromium of Playwright ``pw`` (sync API)."""
    return pw.chromium.launch(executable_path=chromium_path(), args=list(CHROMIUM_ARGS))
