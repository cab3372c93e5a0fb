"""``sysid report``: the page of a lab's run (examples/lab_run.py: labelled with its table log,
calibrated) holds every section and parameter and nothing from outside itself; rendered in a
real headless Chromium (Debian's chromium and chromium-driver, driven by Selenium) its figures
decode, it fits the window's width, and it prints to PDF pages. The browser test skips where
the browser is missing only when SYSID_REQUIRE_BROWSER is unset (``.ci/run`` sets it and
installs the browser); SYSID_REPORT_SCREENSHOT names where its full-page PNG goes."""

from __future__ import annotations

import base64
import importlib.util
import os
import re
import sys
import tempfile
from pathlib import Path

import pytest

from sysid.cli.app import main
from sysid.io.calibration import PARAMETER_NAMES

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
SECTIONS = ("rig", "plan", "parameters", "fits", "faults", "refused", "figures")


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    lab = tmp_path_factory.mktemp("lab")
    spec = importlib.util.spec_from_file_location("examples_lab_run", EXAMPLES / "lab_run.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    assert module.main(["--out-dir", str(lab)]) == 0
    session = lab / "run.csv"
    assert main(["label", str(lab / "imu.csv"), "--plan", "paper2018", "--sidecar",
                 str(lab / "rig.json"), "--table-log", str(lab / "table.csv"),
                 "--out", str(session)]) == 0
    cal = lab / "run.cal.json"
    assert main(["calibrate", str(session), "--out", str(cal)]) == 0
    page = lab / "run.html"
    assert main(["report", str(cal), "--session", str(session), "--out", str(page)]) == 0
    return page


def test_the_page_is_complete_and_self_contained(report: Path) -> None:
    text = report.read_text()
    for section in SECTIONS:
        assert f"<h2 id={section}>" in text
    for name in PARAMETER_NAMES:
        assert f"<code>{name}</code>" in text
    # the labelling's report: the repeat, the missing step, the unplanned dwell, the clock
    for word in ("repeat", "missing", "unplanned", "table clock offset", "SN-0042"):
        assert word in text
    images = re.findall(r"<img [^>]*src='([^']*)'", text)
    assert len(images) == 2 and all(s.startswith("data:image/png;base64,") for s in images)
    assert not re.search(r"<script|<link|(src|href)=['\"]?(https?:|//|file:)", text, re.I)


def test_the_page_says_how_well_the_noise_is_known(report: Path, tmp_path) -> None:
    """Stated densities: 0 dof; the noise taken from this 100 Hz run's data: the gyro's few dof
    and the warning of the calibration's document, in the page's alarm style."""
    assert "degrees of freedom: accelerometer 0, gyro 0 (0: stated)" in report.read_text()
    cal, page = tmp_path / "data.json", tmp_path / "data.html"
    session = report.parent / "run.csv"
    assert main(["calibrate", str(session), "--noise", "data", "--out", str(cal)]) == 0
    assert main(["report", str(cal), "--session", str(session), "--out", str(page)]) == 0
    text = page.read_text()
    assert re.search(r"degrees of freedom: accelerometer [1-9]\d*, gyro [1-9] \(0: stated\)",
                     text)
    assert "<p class=bad>gyro white noise: the data determine it on " in text


def test_without_its_session_the_page_says_what_is_missing(report: Path, tmp_path) -> None:
    cal = report.with_name("run.cal.json")
    alone = tmp_path / "alone.cal.json"
    alone.write_text(cal.read_text().replace(str(report.with_name("run.csv")), "gone.csv"))
    page = tmp_path / "alone.html"
    assert main(["report", str(alone), "--out", str(page)]) == 0
    text = page.read_text()
    assert "No session given (--session)" in text and "<img" not in text
    for name in PARAMETER_NAMES:
        assert f"<code>{name}</code>" in text


def _browser():
    """A headless Chromium through Selenium and the system chromedriver (nothing is
    downloaded), or a skip (a failure when SYSID_REQUIRE_BROWSER is set)."""
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    if importlib.util.find_spec("selenium") is None:
        missing.append("the selenium package (pip install -e '.[test]')")
    if missing:
        if os.environ.get("SYSID_REQUIRE_BROWSER"):
            pytest.fail(f"SYSID_REQUIRE_BROWSER is set and {', '.join(missing)} missing: "
                        "apt-get install -y chromium chromium-driver (.ci/run does)")
        pytest.skip(f"no browser: {', '.join(missing)} missing")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for a in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update",
              "--disable-sync", "--disable-dev-shm-usage", "--window-size=1100,1400",
              f"--user-data-dir={tempfile.mkdtemp(prefix='sysid-chromium-')}"):
        opts.add_argument(a)
    return webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=opts)


def test_the_page_in_a_headless_browser(report: Path, tmp_path: Path) -> None:
    driver = _browser()
    try:
        driver.get(report.as_uri())
        assert driver.title.startswith("Calibration report: unit SN-0042")
        headings = [h.text for h in driver.find_elements("css selector", "h2")]
        assert headings[:3] == ["Sensor and rig", "Plan and schedule", "Parameters"]
        images = driver.execute_script(
            "return Array.from(document.images).map(i => [i.complete, i.naturalWidth, "
            "i.getBoundingClientRect().width])")
        assert len(images) == 2
        for complete, natural, shown in images:
            assert complete and natural > 500 and 300 < shown <= 1100
        rows = driver.execute_script(
            "return document.querySelectorAll('#parameters + p + table tbody tr').length")
        assert rows == len(PARAMETER_NAMES)
        width = driver.execute_script(
            "return [document.documentElement.scrollWidth, window.innerWidth]")
        assert width[0] <= width[1]
        pdf = base64.b64decode(driver.execute_cdp_cmd(
            "Page.printToPDF", {"printBackground": True, "paperWidth": 8.27,
                                "paperHeight": 11.69})["data"])
        assert pdf.startswith(b"%PDF")
        assert 3 <= len(re.findall(rb"/Type\s*/Page[^s]", pdf)) <= 20
        size = driver.execute_cdp_cmd("Page.getLayoutMetrics", {})["cssContentSize"]
        png = base64.b64decode(driver.execute_cdp_cmd("Page.captureScreenshot", {
            "format": "png", "captureBeyondViewport": True,
            "clip": {"x": 0, "y": 0, "width": size["width"], "height": size["height"],
                     "scale": 1}})["data"])
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        shot = Path(os.environ.get("SYSID_REPORT_SCREENSHOT") or tmp_path / "report.png")
        shot.write_bytes(png)  # the whole page, as a user scrolls through it
    finally:
        driver.quit()
