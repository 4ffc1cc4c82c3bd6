"""A screenshot of ``fite view`` in headless Chromium: how docs/img/viewer_demo.png is made.

    python benchmarks/viewer_screenshot.py runs/demo --subject skirt --out docs/img/viewer_demo.png
        [--frame 1] [--colour error|normals] [--layers scan,body]

Needs viser, selenium and Debian's chromium + chromium-driver (the `test` extra and `.ci/run`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from fite.cli import _common_parser
from fite.viewer import commands as view_command


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path)
    p.add_argument("--subject")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--frame", type=int, default=0)
    p.add_argument("--colour", default="error")
    p.add_argument("--layers", default="", help="comma list of toggles to switch on: scan, base, template, body")
    p.add_argument("--size", default="1100,750")
    a = p.parse_args()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    vp = argparse.ArgumentParser(parents=[_common_parser()])
    view_command.add_arguments(vp)
    argv = [str(a.run), "--port", "0", "--no-browser", "--no-progress"] + (["--subject", a.subject] if a.subject else [])
    app = view_command.build_app(vp.parse_args(argv))
    opts = webdriver.ChromeOptions()
    opts.binary_location = "/usr/bin/chromium"
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-gl=angle",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", f"--window-size={a.size}",
                "--hide-scrollbars"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(options=opts, service=Service("/usr/bin/chromedriver"))
    try:
        with app:
            driver.get(app.url)
            deadline = time.monotonic() + 60
            while not app.server.get_clients() and time.monotonic() < deadline:
                time.sleep(0.2)
            app.gui["frame"].value = a.frame
            app.gui["color"].value = a.colour
            for layer in filter(None, a.layers.split(",")):
                app.gui[f"show_{layer.strip()}"].value = True
            time.sleep(5.0)
            driver.execute_script(
                "document.querySelectorAll('.mantine-Notification-root, .mantine-Notifications-notification')"
                ".forEach(e => e.remove())")
            time.sleep(1.0)
            a.out.parent.mkdir(parents=True, exist_ok=True)
            driver.save_screenshot(str(a.out))
    finally:
        driver.quit()
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
