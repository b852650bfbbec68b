"""Takes the README's screenshot of `kraken inspect serve` (docs/inspect-serve.png) in headless Chromium.

    .venv-train/bin/python tools/screenshot_serve.py OUTPUT SCENARIO_ID --predictions A.ktb [--predictions B.ktb]
        [--raw 'GLOB'] [-o docs/inspect-serve.png] [--width 1000]

Needs the train environment (selenium) and Debian's chromium + chromium-driver (`make setup`).
"""

from __future__ import annotations

import argparse
import threading

import cv2
import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("output")
    p.add_argument("scenario_id")
    p.add_argument("--predictions", action="append", default=[])
    p.add_argument("--raw", action="append", default=[])
    p.add_argument("-o", "--out", default="docs/inspect-serve.png")
    p.add_argument("--width", type=int, default=1000, help="width of the PNG written, px")
    args = p.parse_args(argv)

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.support.ui import WebDriverWait

    from kraken.inspect.serve import App, make_server

    server = make_server(App(args.output, predictions=args.predictions, raw=args.raw), "127.0.0.1", 0, quiet=True)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    options = webdriver.ChromeOptions()
    options.binary_location = "/usr/bin/chromium"
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--window-size=1620,1000",
        "--hide-scrollbars",
        "--force-device-scale-factor=1",
    ):
        options.add_argument(arg)
    driver = webdriver.Chrome(options=options, service=Service("/usr/bin/chromedriver"))
    try:
        driver.get(f"http://127.0.0.1:{server.server_address[1]}/scene/{args.scenario_id}")
        WebDriverWait(driver, 30).until(
            lambda d: d.execute_script(
                "return document.getElementById('app').dataset.ready === '1' && "
                "[...document.querySelectorAll('img.layer')].every(i => i.style.display === 'none' || i.complete)"
            )
        )
        shot = cv2.imdecode(np.frombuffer(driver.get_screenshot_as_png(), np.uint8), cv2.IMREAD_COLOR)
    finally:
        driver.quit()
        server.shutdown()
    height = round(shot.shape[0] * args.width / shot.shape[1])
    small = cv2.resize(shot, (args.width, height), interpolation=cv2.INTER_AREA)
    cv2.imwrite(args.out, small, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"{args.out}: {args.width}x{height}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
