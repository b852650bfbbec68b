"""`kraken inspect serve` in a real headless Chromium (Debian's chromium + chromium-driver,
driven by selenium): filter the index, open a scene, toggle channels, move the time slider,
open the prediction overlays; asserts on the DOM and on screenshot pixels.

Marked `train`: selenium is in the train environment's lock (the ETL one pins
typing-extensions below what selenium needs). `make setup` installs the browser packages.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from tests.kraken.inspect.serve.conftest import scene_ids

pytestmark = pytest.mark.train

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


@pytest.fixture(scope="module")
def browser():
    if not (shutil.which(CHROMIUM) and shutil.which(CHROMEDRIVER)):
        pytest.fail(
            f"{CHROMIUM} and {CHROMEDRIVER} are needed (Debian packages chromium, chromium-driver): "
            "`make setup` installs them",
            pytrace=False,
        )
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--window-size=1400,1100",
        "--hide-scrollbars",
        "--force-device-scale-factor=1",
        "--force-color-profile=srgb",
    ):
        options.add_argument(arg)
    driver = webdriver.Chrome(options=options, service=Service(CHROMEDRIVER))
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()


def _wait(driver, condition, timeout=15):
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout).until(condition)


def _open_scene(driver, url):
    from selenium.webdriver.common.by import By

    driver.get(url)
    _wait(driver, lambda d: d.find_element(By.ID, "app").get_attribute("data-ready") == "1")
    # Every visible layer image has arrived.
    _wait(
        driver,
        lambda d: d.execute_script(
            "return [...document.querySelectorAll('img.layer')].every(i => i.style.display === 'none' || i.complete)"
        ),
    )


def _stage_pixels(driver, panel=0) -> np.ndarray:
    """The RGB pixels of one panel's stage (raster layers and vectors) in a screenshot."""
    import cv2
    from selenium.webdriver.common.by import By

    stage = driver.find_elements(By.CSS_SELECTOR, ".stage")[panel]
    driver.execute_script("arguments[0].scrollIntoView()", stage)
    rect = driver.execute_script(
        "const r = arguments[0].getBoundingClientRect(); return [r.x, r.y, r.width, r.height]", stage
    )
    shot = cv2.imdecode(np.frombuffer(driver.get_screenshot_as_png(), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    x, y, w, h = (int(round(v)) for v in rect)
    return shot[max(y, 0) : y + h, max(x, 0) : x + w]


def _count_colour(pixels: np.ndarray, rgb, tol=3) -> int:
    return int((np.abs(pixels.astype(int) - np.array(rgb)).max(axis=-1) <= tol).sum())


def test_filter_the_index_and_open_a_scene(served_output, run_app, browser):
    from selenium.webdriver.common.by import By

    output, _, _ = served_output
    app = run_app(output, count_in_background=False)
    ids = scene_ids(output)
    browser.get(app.base + "/")
    rows = browser.find_elements(By.CSS_SELECTOR, "#scenes tbody tr")
    assert [r.get_attribute("data-id") for r in rows] == ids
    box = browser.find_element(By.NAME, "q")
    box.send_keys(ids[6][:5])
    browser.find_element(By.ID, "apply").click()
    _wait(browser, lambda d: "q=" in d.current_url)
    shown = [r.get_attribute("data-id") for r in browser.find_elements(By.CSS_SELECTOR, "#scenes tbody tr")]
    assert shown == [i for i in ids if ids[6][:5] in i] and len(shown) < len(ids)
    browser.find_element(By.LINK_TEXT, ids[6]).click()
    _wait(browser, lambda d: d.find_element(By.ID, "app").get_attribute("data-ready") == "1")
    from kraken.inspect.output import Output

    sample = Output(str(output)).sample(ids[6])[0]
    agents = browser.find_elements(By.CSS_SELECTOR, "g.agent")
    assert len(agents) == sample.num_agents
    assert sorted(int(a.get_attribute("data-id")) for a in agents) == sorted(sample.id.tolist())
    labels = browser.find_elements(By.CSS_SELECTOR, "g.agent text.label")
    assert sum(t.text.startswith("P") for t in labels) == int(sample.is_predict.sum())
    assert sum(t.text == "I" for t in labels) == int(sample.is_interest.sum())
    sdc = browser.find_elements(By.CSS_SELECTOR, f"g.agent[data-id='{int(sample.id[sample.is_sdc][0])}'] polygon.body")
    assert sdc[0].get_attribute("stroke") == "#fff"  # the SDC is outlined


def test_channels_time_slider_and_prediction_overlays(served_output, run_app, browser):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    from kraken.inspect.draw import MODE_COLORS
    from kraken.inspect.output import Output
    from kraken.raster.render import COLORS

    output, raw, preds = served_output
    out = Output(str(output))
    # The scene with the most crosswalk pixels that has agents to predict.
    samples = {k: out.sample(k)[0] for k in scene_ids(output)}
    sid = max((k for k, s in samples.items() if s.is_predict.any()), key=lambda k: (samples[k].raster_map[4] > 0).sum())
    sample = samples[sid]
    app = run_app(output, predictions=preds, raw=raw, count_in_background=False)
    _open_scene(browser, f"{app.base}/scene/{sid}")

    # Two panels side by side (model, baseline), each with six modes per predicted agent.
    panels = browser.find_elements(By.CSS_SELECTOR, ".panel")
    assert len(panels) == 2 and "oracle-model" in panels[0].text and "cv-baseline" in panels[1].text
    for panel in panels:
        assert len(panel.find_elements(By.CSS_SELECTOR, "polyline.mode")) == 6 * int(sample.is_predict.sum())
        assert len(panel.find_elements(By.CSS_SELECTOR, "table.metrics tbody tr")) == int(sample.is_predict.sum())

    # A toggled-off channel's colour disappears from the picture; a toggled-on one appears.
    before = _stage_pixels(browser)
    assert _count_colour(before, COLORS["crosswalk"]) > 20
    browser.find_element(By.ID, "layer-crosswalk").click()
    after = _stage_pixels(browser)
    assert _count_colour(after, COLORS["crosswalk"]) == 0
    assert _count_colour(after, COLORS["road_area"]) > 1000  # the others stay
    assert _count_colour(before, COLORS["bike_lane"]) == 0
    browser.find_element(By.ID, "layer-lane_speed_limit").click()
    _wait(
        browser,
        lambda d: d.execute_script(
            "const i = document.querySelector('img.layer[data-layer=lane_speed_limit]'); return i.complete && i.naturalWidth > 0"
        ),
    )
    assert browser.find_element(By.CSS_SELECTOR, "img.layer[data-layer=lane_speed_limit]").is_displayed()

    # The prediction overlay: the best mode's colour is there, and gone when switched off.
    best = MODE_COLORS[0]
    assert _count_colour(_stage_pixels(browser, 1), best, tol=8) > 5
    browser.find_element(By.ID, "show-predictions").click()
    assert _count_colour(_stage_pixels(browser, 1), best, tol=8) == 0
    browser.find_element(By.ID, "show-predictions").click()

    # Hovering an agent shows its values, the metrics of both files included.
    target = int(sample.id[np.flatnonzero(sample.is_predict)[0]])
    agent = browser.find_element(By.CSS_SELECTOR, f".panel[data-panel='0'] g.agent[data-id='{target}'] polygon.body")
    ActionChains(browser).move_to_element(agent).perform()
    info = browser.find_element(By.ID, "info").text
    assert f"agent id {target}" in info and "to predict (difficulty" in info
    metrics = [a["metrics"] for f in app.app.scenes.scene(sid)["predictions"] for a in f["agents"] if a["id"] == target]
    for name, m in zip(("oracle-model", "cv-baseline"), metrics):
        assert (f"{name} @" in info) == bool(m)

    # The time slider walks the raw record's 91 steps; boxes move with it.
    slider = browser.find_element(By.ID, "time-slider")
    assert slider.get_attribute("max") == "90" and slider.get_attribute("value") == "10"
    label = browser.find_element(By.ID, "time-label")
    assert "step 10 of 90" in label.text
    moving = int(sample.id[np.argmax(np.hypot(sample.current[:, 3], sample.current[:, 4]))])
    selector = f".panel[data-panel='0'] polygon.raw-box[data-id='{moving}']"
    at_10 = browser.find_element(By.CSS_SELECTOR, selector).get_attribute("points")
    slider.click()  # focus; a click on the middle also moves it
    slider.send_keys(Keys.HOME)
    for _ in range(40):
        slider.send_keys(Keys.ARROW_RIGHT)
    assert "step 40 of 90" in label.text and "t = 3.0 s" in label.text
    assert browser.find_element(By.CSS_SELECTOR, selector).get_attribute("points") != at_10
    browser.find_element(By.ID, "play").click()
    _wait(browser, lambda d: "step 40 " not in d.find_element(By.ID, "time-label").text)
    browser.find_element(By.ID, "play").click()


def test_the_vector_map_toggle_and_every_agents_trails(served_output, run_app, browser):
    from selenium.webdriver.common.by import By

    from kraken.inspect.draw import VECTOR_COLORS
    from kraken.inspect.output import Output

    output, _, _ = served_output
    sid = scene_ids(output)[0]
    sample = Output(str(output)).sample(sid)[0]
    app = run_app(output, count_in_background=False)
    _open_scene(browser, f"{app.base}/scene/{sid}")

    # Every agent's history and future, not only the SDC's and the scored agents'.
    histories = browser.find_elements(By.CSS_SELECTOR, "g.trajectories polyline.history")
    futures = browser.find_elements(By.CSS_SELECTOR, "g.trajectories polyline.future")
    scored = int(sample.is_sdc.sum() + sample.is_predict.sum())
    assert len(histories) == int((sample.history_valid.sum(1) > 1).sum()) > scored
    assert len(futures) == int(sample.future_valid.any(1).sum())
    with_trails = _stage_pixels(browser)
    browser.find_element(By.ID, "show-trails").click()
    without = _stage_pixels(browser)
    assert (np.abs(with_trails.astype(int) - without).max(-1) > 40).sum() > 200
    browser.find_element(By.ID, "show-trails").click()

    # The vector map starts hidden; its lanes show in their colour when switched on, and go again.
    lane = VECTOR_COLORS["lane"]
    assert _count_colour(_stage_pixels(browser), lane, tol=40) == 0
    browser.find_element(By.ID, "show-vector-map").click()
    assert browser.find_elements(By.CSS_SELECTOR, "g.vector-map polyline.lane")
    assert _count_colour(_stage_pixels(browser), lane, tol=40) > 200
    browser.find_element(By.ID, "show-vector-map").click()
    assert _count_colour(_stage_pixels(browser), lane, tol=40) == 0
