"""The console in a real headless Chromium against the real service on loopback: every page renders,
activation and rollback through the page switch the served version (with the admin token only), a
goal uploaded through the page is the one /v1/reward uses, and the inspect view draws the points."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.support.ui import Select

from metric.wire import decode_png, encode_png
from tests.ui.conftest import scenes
from tests.utils.browser import browser, console_problems, page_error, visible, wait_for
from tests.utils.service import MODEL, TOKEN, Server, direct_rewards

# The first test may install chromium (tests/utils/browser.py), which outlasts the default 300 s.
pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def driver(tmp_path_factory: pytest.TempPathFactory) -> Iterator[WebDriver]:
    with browser(tmp_path_factory.mktemp("chromium")) as session:
        yield session


@pytest.fixture()
def client(server: Server) -> Iterator[httpx.Client]:
    with server.client() as c:
        yield c


def open_page(driver: WebDriver, server: Server, page: str) -> None:
    driver.get(f"{server.url}/ui/{page}")
    wait_for(driver, lambda d: d.execute_script("return document.readyState") == "complete", f"/ui/{page}")


def active(client: httpx.Client, name: str = MODEL) -> int:
    return int(client.get(f"/v1/models/{name}").json()["active"])


def set_token(driver: WebDriver, token: str | None) -> None:
    if token is None:
        driver.find_element(By.ID, "token-forget").click()
    else:
        driver.find_element(By.ID, "token").send_keys(token)
        driver.find_element(By.ID, "token-use").click()


def click_version(driver: WebDriver, version: int) -> None:
    css = f'section[data-model="{MODEL}"] button.activate[data-version="{version}"]'
    wait_for(driver, lambda d: visible(d, css), f"the button for version {version}")[0].click()


def png_file(tmp: Path, name: str, image: np.ndarray, mode: str = "RGB") -> str:
    path = tmp / name
    Image.fromarray(image).convert(mode).save(path)
    return str(path)


def test_every_page_renders(driver: WebDriver, server: Server) -> None:
    driver.get_log("browser")
    checks = {
        "models": f'section[data-model="{MODEL}"] tbody tr',
        "goals": "#goals p, #goals .goal",
        "load": '#transports tr[data-transport="http"]',
        "inspect": "#model option",
    }
    for page, css in checks.items():
        open_page(driver, server, page)
        wait_for(driver, lambda d, css=css: visible(d, css), f"the {page} page's content")
        assert driver.find_element(By.TAG_NAME, "h1").text == page.capitalize()
        assert page_error(driver) == "", page
        # Every request the page made went to the service itself.
        fetched = driver.execute_script("return performance.getEntriesByType('resource').map((e) => e.name)")
        assert fetched and all(url.startswith(f"{server.url}/") for url in fetched), fetched
    rows = driver.find_elements(By.CSS_SELECTOR, "#model option")
    assert [r.get_attribute("value") for r in rows] == [MODEL, "weighted", "pixels"]
    # No CSP violation, no uncaught error on any page.
    assert console_problems(driver) == []


def test_the_csp_runs_no_inline_script(driver: WebDriver, server: Server) -> None:
    open_page(driver, server, "goals")
    driver.get_log("browser")
    # What a goal id or a manifest would become if some page ever parsed it as HTML (a <script>
    # inserted so never runs anyway; the inline handler is what the CSP must stop).
    driver.execute_script(
        'document.body.insertAdjacentHTML(\'beforeend\', \'<img src="/nowhere" onerror="window.ran = 1">'
        "<script>window.ran = 2</script>');"
    )
    wait_for(
        driver, lambda d: any("Content Security Policy" in m for m in console_problems(d)), "the CSP report"
    )
    assert driver.execute_script("return window.ran === undefined")


def test_models_page_shows_versions_and_manifests(driver: WebDriver, server: Server) -> None:
    open_page(driver, server, "models")
    rows = wait_for(driver, lambda d: visible(d, f'section[data-model="{MODEL}"] tbody tr'), "versions")
    assert [r.get_attribute("data-version") for r in rows] == ["3", "2", "1"]
    assert "refused" in rows[0].text and "sha256" in rows[0].find_element(By.CSS_SELECTOR, ".refusal").text
    assert "active" in rows[1].text and "loaded" in rows[1].text
    section = f'section[data-model="{MODEL}"]'
    assert not visible(driver, f'{section} tr.manifest[data-version="2"]')
    driver.find_element(By.CSS_SELECTOR, f'{section} tr[data-version="2"] button.manifest-toggle').click()
    manifest = wait_for(driver, lambda d: visible(d, f'{section} tr.manifest[data-version="2"] pre'), "it")[0]
    assert "val_fraction 0.34" in rows[1].text  # the training column
    assert '"val_fraction": 0.34' in manifest.text and '"weights_sha256"' in manifest.text


def test_admin_actions_need_the_token(driver: WebDriver, server: Server, client: httpx.Client) -> None:
    open_page(driver, server, "models")
    set_token(driver, None)
    click_version(driver, 1)
    error = wait_for(driver, lambda d: page_error(d), "the refusal")
    assert "401" in error and "enter the admin token" in error and "Traceback" not in error
    set_token(driver, "wrong-token")
    click_version(driver, 1)
    wait_for(driver, lambda d: "is the token right" in page_error(d), "the refusal of a wrong token")
    assert active(client) == 2
    set_token(driver, None)


def test_activation_and_rollback_through_the_page(
    driver: WebDriver, server: Server, client: httpx.Client
) -> None:
    open_page(driver, server, "models")
    set_token(driver, TOKEN)
    assert TOKEN not in driver.current_url
    assert driver.execute_script("return sessionStorage.getItem('dpn-admin-token')") == TOKEN
    assert driver.find_element(By.ID, "token").get_attribute("value") == ""  # not left in the field
    open_page(driver, server, "models")  # entered once: still there on the next page load
    assert driver.find_element(By.ID, "token-state").text == "token set for this tab"
    click_version(driver, 1)  # "Roll back to 1"
    wait_for(driver, lambda d: "version 1 is active" in d.find_element(By.ID, "notice").text, "the rollback")
    assert active(client) == 1
    served = client.post("/v1/embed", json={"images": [encode_png(scenes(1, 0)[0])]})
    assert served.headers["X-Model-Version"] == "1"
    click_version(driver, 2)  # "Activate 2"
    wait_for(
        driver, lambda d: "version 2 is active" in d.find_element(By.ID, "notice").text, "the activation"
    )
    assert active(client) == 2
    set_token(driver, None)


def test_a_goal_uploaded_through_the_page_is_used_by_reward(
    driver: WebDriver, server: Server, client: httpx.Client, repo: Path, tmp_path: Path
) -> None:
    goal = scenes(1, 11)[0]
    open_page(driver, server, "goals")
    driver.find_element(By.ID, "goal-id").send_keys("from-page")
    driver.find_element(By.ID, "goal-file").send_keys(png_file(tmp_path, "goal.png", goal))
    driver.find_element(By.ID, "goal-submit").click()
    wait_for(
        driver, lambda d: visible(d, '.goal[data-goal="from-page"] img[src^="data:image/png"]'), "the card"
    )
    stored = decode_png(client.get("/v1/goals/from-page").json()["image"])
    np.testing.assert_array_equal(stored, goal)  # the page sent the file's own pixels
    obs = scenes(3, 12)
    r = client.post("/v1/reward", json={"images": [encode_png(o) for o in obs], "goal_id": "from-page"})
    assert r.status_code == 200, r.text
    rewards, _ = direct_rewards(repo, active(client), obs, goal)
    np.testing.assert_allclose(r.json()["rewards"], rewards, rtol=1e-5, atol=1e-5)


def test_goal_upload_resizes_and_deletes(
    driver: WebDriver, server: Server, client: httpx.Client, tmp_path: Path
) -> None:
    big = np.repeat(np.repeat(scenes(1, 13)[0], 2, axis=0), 2, axis=1)  # 64x64 with alpha: still taken
    open_page(driver, server, "goals")
    driver.find_element(By.ID, "goal-id").send_keys("resized")
    driver.find_element(By.ID, "goal-file").send_keys(png_file(tmp_path, "big.png", big, "RGBA"))
    driver.find_element(By.ID, "goal-submit").click()
    wait_for(driver, lambda d: visible(d, '.goal[data-goal="resized"]'), "the resized goal")
    info = client.get("/v1/goals/resized").json()
    assert (info["width"], info["height"]) == (32, 32)
    driver.find_element(By.CSS_SELECTOR, '.goal[data-goal="resized"] button.delete').click()
    wait_for(driver, lambda d: not visible(d, '.goal[data-goal="resized"]'), "the card to go")
    assert client.get("/v1/goals/resized").status_code == 404


def test_errors_are_shown_in_the_page(driver: WebDriver, server: Server, tmp_path: Path) -> None:
    open_page(driver, server, "goals")
    driver.find_element(By.ID, "goal-id").send_keys("no spaces allowed")
    driver.find_element(By.ID, "goal-file").send_keys(png_file(tmp_path, "g.png", scenes(1, 3)[0]))
    driver.find_element(By.ID, "goal-submit").click()
    error = wait_for(driver, lambda d: page_error(d), "the refusal")
    assert "400" in error and "goal_id" in error and "Traceback" not in error


def inspect(
    driver: WebDriver, server: Server, model: str, goal: str, frame: int | None, upload: str = ""
) -> None:
    open_page(driver, server, "inspect")
    wait_for(driver, lambda d: visible(d, f'#goal option[value="{goal}"]'), "the goal list")
    Select(driver.find_element(By.ID, "model")).select_by_value(model)
    wait_for(driver, lambda d: "held-out episodes" in d.find_element(By.ID, "frames-info").text, "frames")
    Select(driver.find_element(By.ID, "goal")).select_by_value(goal)
    if frame is None:
        driver.find_element(By.ID, "source-file").click()
        driver.find_element(By.ID, "obs-file").send_keys(upload)
    else:
        field = driver.find_element(By.ID, "frame-index")
        field.clear()
        field.send_keys(str(frame))
    driver.find_element(By.ID, "inspect-run").click()
    wait_for(driver, lambda d: visible(d, "#result"), "the inspect result")


def circles(driver: WebDriver, stage: str) -> list:
    return driver.find_elements(By.CSS_SELECTOR, f"#{stage} svg circle")


def test_inspect_draws_the_points_over_both_images(
    driver: WebDriver, server: Server, client: httpx.Client
) -> None:
    goal = scenes(1, 21)[0]
    assert client.put("/v1/goals/inspect-goal", json={"image": encode_png(goal)}).status_code == 200
    inspect(driver, server, MODEL, "inspect-goal", frame=3)
    frame = client.get("/v1/frames/3", params={"model": MODEL}).json()["image"]
    reward = client.post("/v1/reward", json={"images": [frame], "goal_id": "inspect-goal"}).json()
    assert driver.find_element(By.ID, "reward").text == f"{reward['rewards'][0]:.4f}"
    assert driver.find_element(By.ID, "distance").text == f"{reward['distances'][0]:.4f}"
    points = client.post("/v1/points", json={"images": [frame, encode_png(goal)]}).json()["points"]
    for stage, row in (("obs-stage", points[0]), ("goal-stage", points[1])):
        drawn = circles(driver, stage)
        assert len(drawn) == 8
        for circle, (x, y) in zip(drawn, row, strict=True):
            assert float(circle.get_attribute("cx")) == pytest.approx((x + 1) * 50, abs=0.01)
            assert float(circle.get_attribute("cy")) == pytest.approx((y + 1) * 50, abs=0.01)
    assert len(driver.find_elements(By.CSS_SELECTOR, "#contributions tbody tr")) == 8
    assert "8 feature points" in driver.find_element(By.ID, "shown").text


def test_inspect_sizes_points_by_weight_and_explains_pixels(
    driver: WebDriver, server: Server, client: httpx.Client, tmp_path: Path
) -> None:
    client.put("/v1/goals/inspect-goal", json={"image": encode_png(scenes(1, 21)[0])})
    inspect(driver, server, "weighted", "inspect-goal", None, png_file(tmp_path, "obs.png", scenes(1, 5)[0]))
    drawn = circles(driver, "obs-stage")
    # Point 0 weighs 0: it is not drawn.
    assert [c.get_attribute("data-index") for c in drawn] == [str(i) for i in range(1, 8)]
    radii = {c.get_attribute("data-index"): float(c.get_attribute("r")) for c in drawn}
    assert radii["1"] < radii["2"] < radii["3"]  # weights 0.5, 1, 2
    inspect(driver, server, "pixels", "inspect-goal", frame=0)
    assert circles(driver, "obs-stage") == [] and circles(driver, "goal-stage") == []
    shown = driver.find_element(By.ID, "shown").text
    assert "the two images only" in shown and "pixel" in shown
    assert page_error(driver) == ""


# Read in one script: the page replaces its tables every 2 s, so elements held across calls go stale.
LOAD_STATE = """
const cells = [...document.querySelectorAll('#transports tr[data-transport="http"] td')].map((c) => c.textContent);
const line = document.querySelector('#chart svg polyline[data-transport="http"]');
const batch = document.querySelector('#batches tr[data-model="reacher"]');
return {cells, points: line ? line.getAttribute("points") : "", batch: batch ? batch.textContent : ""};
"""


def test_load_page_charts_the_traffic(driver: WebDriver, server: Server, client: httpx.Client) -> None:
    open_page(driver, server, "load")
    body = {"images": [encode_png(s) for s in scenes(4, 1)]}

    def busy(d: WebDriver) -> dict | None:
        for _ in range(5):
            client.post("/v1/embed", json=body)
        state = d.execute_script(LOAD_STATE)
        cells = state["cells"]
        return (
            state if cells and cells[1] not in ("—", "0.0") and cells[5] != "—" and state["points"] else None
        )

    state = wait_for(driver, busy, "a request rate, a p50 latency and the chart's line", timeout=30)
    assert float(state["cells"][4]) > 0  # requests in all
    assert len(state["points"].split()) >= 1
    assert state["batch"].startswith(MODEL) and state["batch"].endswith("2")  # dpn_active_version
    assert page_error(driver) == ""
