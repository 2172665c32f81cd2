"""GET /demo: a self-contained page, and the demo working in a real headless Chromium (/docs: test_docs).

The browser test saves its screenshot under the test's tmp folder, or where REACHCAST_DEMO_PNG says:
``REACHCAST_DEMO_PNG=scripts/results/demo.png REACHCAST_DEMO_CHECKPOINT=model/weights/default
python -m pytest tests/demo`` refreshes the picture in docs/results.md.
Where Chromium is missing it is skipped, saying so (``.ci/run`` installs it).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import httpx

from tests.demo.browser import EXTERNAL, Browser, needs_chromium


def test_demo_page_is_self_contained(live):
    r = httpx.get(live.url + "/demo", timeout=30)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "/v1/stream" in r.text and "<script" in r.text
    assert not EXTERNAL.search(r.text), EXTERNAL.search(r.text)


def page_state(browser):
    return json.loads(browser.evaluate("JSON.stringify(document.body.dataset)") or "{}")


@needs_chromium
def test_demo_streams_and_draws_in_chromium(live, tmp_path):
    shot = Path(os.environ.get("REACHCAST_DEMO_PNG") or tmp_path / "demo.png")
    with Browser.launch(tmp_path / "profile") as browser:
        browser.navigate(live.url + "/demo")
        deadline = time.monotonic() + 90
        state = {}
        while time.monotonic() < deadline:
            state = page_state(browser)
            if int(state.get("forecasts", 0)) >= 40 and int(state.get("agents", 0)) >= 4:
                break
            time.sleep(0.25)
        assert state.get("status", "").startswith("streaming"), state
        assert int(state["forecasts"]) >= 40 and int(state["agents"]) >= 4, state
        drawn = browser.evaluate("""(() => { const c = document.getElementById('view');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
            for (let i = 0; i < d.length; i += 4) if (d[i + 3] > 0 && d[i + 1] > d[i] + 40) n++;
            return n; })()""")
        assert drawn > 200, "no green (feasible) forecast pixels were drawn"
        browser.screenshot(shot)
        dropped_csv_is_replayed(browser)
    assert shot.stat().st_size > 10_000


def wait_for(browser, ok, timeout_s=60):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = page_state(browser)
        if ok(state):
            return state
        time.sleep(0.25)
    return page_state(browser)


def dropped_csv_is_replayed(browser):
    # A CSV dropped on the page, as a user would (a File in a DataTransfer): its own scene replaces the built-in.
    rows = ["frame,id,x,y"] + [f"{10 * k},{i},{0.4 * k},{2.0 * i}" for k in range(60) for i in range(3)]
    browser.evaluate(f"""(() => {{
        const dt = new DataTransfer();
        dt.items.add(new File([{json.dumps(chr(10).join(rows))}], "walkers.csv", {{type: "text/csv"}}));
        document.getElementById("drop").dispatchEvent(new DragEvent("drop", {{dataTransfer: dt, bubbles: true}}));
    }})()""")
    state = wait_for(browser, lambda s: "walkers.csv" in s.get("status", "") and int(s.get("forecasts", 0)) >= 5)
    assert "walkers.csv" in state["status"] and int(state["forecasts"]) >= 5, state
    assert int(state["agents"]) == 3, state
