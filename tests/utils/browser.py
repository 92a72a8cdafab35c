"""A real headless Chromium for the console tests, driven by selenium through Debian's chromedriver.

`browser(tmp)` installs chromium and chromium-driver with deploy/browser.sh where they are missing
(root and apt-get: CI, this machine) and skips, naming why, only where that cannot be done. The
browser gets a fresh profile and every background service off: the test machine has no network,
and Chromium would otherwise keep dialling out (and flood refused connections)."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from selenium import webdriver
from selenium.common.exceptions import StaleElementReferenceException, TimeoutException
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.remote.webelement import WebElement
from selenium.webdriver.support.ui import WebDriverWait

ROOT = Path(__file__).parents[2]
FLAGS = (
    "--headless",
    "--no-sandbox",  # tests run as root, where Chromium's sandbox will not start
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",  # containers give /dev/shm 64 MB
    "--no-proxy-server",  # loopback only, whatever the environment's proxy says
    "--window-size=1280,1100",
)


def binaries() -> tuple[str, str] | None:
    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    return (chromium, driver) if chromium and driver else None


def ensure_browser() -> tuple[str, str]:
    """(chromium, chromedriver), installed first where missing; pytest.skip with the reason where
    they cannot be. `make test` runs deploy/browser.sh before pytest; a test module that installs
    here needs a timeout above the apt-get run (tests/ui/test_console.py: 600 s)."""
    found = binaries()
    if found is None:
        run = subprocess.run(
            [str(ROOT / "deploy" / "browser.sh")], capture_output=True, text=True, timeout=540
        )
        found = binaries()
        if found is None:
            reason = (run.stderr.strip().splitlines() or ["deploy/browser.sh failed"])[-1]
            pytest.skip(f"no headless Chromium: {reason}")
    return found


@contextmanager
def browser(profile: Path) -> Iterator[WebDriver]:
    """One headless Chromium with a fresh profile in `profile`, closed at the end of the block."""
    chromium, driver = ensure_browser()
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for flag in (*FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    # The page's console (CSP violations, script errors) is read back by the tests.
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    session = webdriver.Chrome(options=options, service=Service(executable_path=driver))
    session.set_page_load_timeout(30)
    try:
        yield session
    finally:
        session.quit()


def wait_for(driver: WebDriver, check: Callable[[WebDriver], Any], what: str, timeout: float = 20.0) -> Any:
    """`check(driver)`'s first truthy value; on timeout an AssertionError naming `what` and the
    page's error box (what a user would have seen)."""
    try:
        # A page that re-renders replaces the elements a check holds: poll again.
        wait = WebDriverWait(driver, timeout, 0.05, ignored_exceptions=[StaleElementReferenceException])
        return wait.until(check)
    except TimeoutException:
        shown = driver.find_elements(By.ID, "error")
        message = shown[0].text if shown else ""
        raise AssertionError(f"timed out waiting for {what}; the page's error box says {message!r}") from None


def visible(driver: WebDriver, css: str) -> list[WebElement]:
    """The displayed elements matching `css`; [] while the page is replacing them (poll again)."""
    try:
        return [e for e in driver.find_elements(By.CSS_SELECTOR, css) if e.is_displayed()]
    except StaleElementReferenceException:
        return []


def page_error(driver: WebDriver) -> str:
    """The text of the page's error box, '' when hidden."""
    box = driver.find_element(By.ID, "error")
    return box.text if box.is_displayed() else ""


def console_problems(driver: WebDriver) -> list[str]:
    """Severe entries of the page's console since the last call (CSP violations, uncaught errors)."""
    return [entry["message"] for entry in driver.get_log("browser") if entry["level"] == "SEVERE"]
