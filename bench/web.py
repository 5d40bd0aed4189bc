"""The web pages' figures (issue 14), in Debian's chromium against a running ``brass up``:
time to interactive of each page (navigation to the page's ready mark; goal <= 1 s on
loopback) and a joint slider drag -> FK through the gateway -> arrow redrawn (goal p50 <= 50 ms).
Also saves a screenshot of each page in ``docs/screens/``.

    brass up &   # then
    python bench/web.py [--url http://127.0.0.1:8888] [--drags 50]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from brass.settings import Settings  # noqa: E402

PAGES = {
    "/": "body",
    "/apps/kinematics": "body[data-ready='1']",
    "/apps/grasping": "body[data-ready='1']",
    "/services": "main h2",
    "/docs": ".opblock",
}

# In the page: move joint 1 to each of `n` values; the time from the slider's input event to
# the canvas being drawn with the new FK answer.
DRAGS = """async (n) => {
  const input = document.querySelector("#joints input");
  const canvas = document.getElementById("scene");
  const times = [];
  for (let i = 0; i < n; i++) {
    const drawn = Number(canvas.dataset.drawn);
    const began = performance.now();
    input.value = String(-1.5 + (3 * i) / n);
    input.dispatchEvent(new Event("input"));
    while (Number(canvas.dataset.drawn) === drawn) await new Promise((r) => setTimeout(r, 0));
    times.push(performance.now() - began);
  }
  return times;
}"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default=Settings.from_env().client_url())
    parser.add_argument("--drags", type=int, default=50)
    parser.add_argument("--chromium", default=shutil.which("chromium") or "chromium")
    args = parser.parse_args()
    screens = ROOT / "docs" / "screens"
    screens.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=args.chromium, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        for path, ready in PAGES.items():
            page.goto(args.url + path)  # once to warm the workers of its queues
            page.wait_for_selector(ready, timeout=60_000)
            times = []
            for _ in range(5):
                began = time.perf_counter()
                page.goto(args.url + path)
                page.wait_for_selector(ready, timeout=60_000)
                times.append(time.perf_counter() - began)
            print(
                f"{path:18} time to interactive: median {statistics.median(times) * 1000:.0f} ms, "
                f"max {max(times) * 1000:.0f} ms (5 loads, warm)"
            )
            if path == "/apps/grasping":  # a part and its grasps, for the picture
                page.select_option("#parts", "L_bracket.json")
                page.click("#analyse")
                page.wait_for_selector("#whiskers:not([hidden])", timeout=120_000)
            name = path.strip("/").replace("/", "-") or "index"
            page.screenshot(path=str(screens / f"{name}.png"))
        page.goto(args.url + "/apps/kinematics")
        page.wait_for_selector(PAGES["/apps/kinematics"])
        page.evaluate(DRAGS, 5)  # warm-up
        drags = page.evaluate(DRAGS, args.drags)
        q = statistics.quantiles(drags, n=20)
        print(
            f"slider drag -> arrow redrawn ({args.drags} drags, 4 FK calls each): "
            f"p50 {statistics.median(drags):.1f} ms, p95 {q[18]:.1f} ms"
        )
        browser.close()


if __name__ == "__main__":
    main()
