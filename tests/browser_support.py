"""Debian's chromium as the browser tests and bench/bench_web.py launch it (Playwright's own browser download is not
reachable here): headless, WebGL through SwiftShader, and none of its background connections, which this machine's
closed network refuses."""

from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def launch(playwright):
    """A headless chromium of ``playwright`` (``sync_playwright()``'s), for pages on localhost."""
    return playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
