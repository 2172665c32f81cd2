"""A headless Chromium driven over the DevTools protocol (its own WebSocket), for the /demo and /docs tests.

    with Browser.launch(tmp_dir) as browser:
        browser.navigate(url); browser.evaluate("document.title"); browser.screenshot(path)
"""

from __future__ import annotations

import base64
import itertools
import json
import re
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.sync.client import ClientConnection, connect

CANDIDATES = ("chromium", "chromium-browser", "google-chrome")
START_TIMEOUT_S = 60.0


def find_chromium() -> str | None:
    return next((p for p in map(shutil.which, CANDIDATES) if p), None)


needs_chromium = pytest.mark.skipif(
    find_chromium() is None, reason="Chromium is not installed (apt-get install chromium; .ci/run installs it)")
# A reference in HTML or CSS to another host: a self-contained page has none.
EXTERNAL = re.compile(r"""(?:src|href)\s*=\s*["']?(?:https?:)?//|@import|url\(\s*["']?(?:https?:)?//""", re.I)


class Browser:
    def __init__(self, proc: subprocess.Popen, page: ClientConnection) -> None:
        self.proc = proc
        self.page = page
        self._ids = itertools.count(1)

    @classmethod
    def launch(cls, profile: Path, width: int = 1000, height: int = 880, *, offline: bool = False) -> Browser:
        """``offline``: every host name but 127.0.0.1 fails to resolve, as on a machine with no network."""
        exe = find_chromium()
        if exe is None:
            raise FileNotFoundError("no Chromium found (Debian package: chromium)")
        argv = [exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--no-first-run", "--remote-debugging-port=0", "--remote-debugging-address=127.0.0.1",
                f"--user-data-dir={profile}", f"--window-size={width},{height}"]
        if offline:
            argv.append("--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1")
        argv.append("about:blank")
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            port = _devtools_port(profile, proc)
            targets = httpx.get(f"http://127.0.0.1:{port}/json/list", timeout=10).json()
            url = next(t["webSocketDebuggerUrl"] for t in targets if t["type"] == "page")
            return cls(proc, connect(url, max_size=None, open_timeout=30, legacy=True))
        except BaseException:
            proc.kill()
            proc.wait(10)
            raise

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        ident = next(self._ids)
        self.page.send(json.dumps({"id": ident, "method": method, "params": params}))
        while True:
            reply = json.loads(self.page.recv(timeout=60))
            if reply.get("id") == ident:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def navigate(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def before_each_page(self, script: str) -> None:
        """Run ``script`` in every page this browser opens from now on, before the page's own scripts."""
        self.call("Page.enable")  # the script is registered only with the Page domain on
        self.call("Page.addScriptToEvaluateOnNewDocument", source=script)

    def wait_for(self, expression: str, timeout_s: float = 60.0) -> Any:
        """The value of ``expression`` once it is truthy; TimeoutError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = self.evaluate(expression)
            if value:
                return value
            time.sleep(0.2)
        raise TimeoutError(f"{expression!r} stayed falsy for {timeout_s} s")

    def evaluate(self, expression: str) -> Any:
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result.get("result", {}).get("value")

    def screenshot(self, path: Path) -> None:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.page.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


def _devtools_port(profile: Path, proc: subprocess.Popen) -> int:
    # Chromium writes the port it picked (--remote-debugging-port=0) into this file once it listens.
    marker = profile / "DevToolsActivePort"
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"chromium exited with {proc.returncode}")
        if marker.exists():
            first = marker.read_text().split("\n", 1)[0].strip()
            if first.isdigit():
                return int(first)
        time.sleep(0.1)
    raise TimeoutError(f"chromium did not open its DevTools port within {START_TIMEOUT_S} s")
