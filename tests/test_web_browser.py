"""The web page end to end: the real server (``skyfix server`` on 127.0.0.1) with uploaded
segments, heartbeats, a located run and crops, driven in Debian's headless Chromium by
Playwright (never a downloaded browser). Screenshots of each view go to test-artifacts/web/."""

import os
import shutil
import time
from pathlib import Path

import httpx
import pytest

CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts" / "web"
CHROME_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
               "--no-first-run", "--disable-background-networking",
               "--disable-component-update", "--disable-sync"]

pytestmark = [pytest.mark.browser, pytest.mark.slow]

try:
    from playwright.sync_api import sync_playwright
except ImportError:  # pragma: no cover - depends on the environment
    sync_playwright = None

if not (os.path.exists(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
    pytest.skip(f"browser tests need Debian's chromium at {CHROMIUM} "
                "(apt-get install chromium chromium-driver)", allow_module_level=True)
if sync_playwright is None:
    pytest.skip("browser tests need the playwright Python package (pip install playwright; "
                "never 'playwright install': the tests drive /usr/bin/chromium)",
                allow_module_level=True)

pytest.importorskip("fastapi")
from skyfix.server.testing import ServerProcess  # noqa: E402
from skyfix.server.web.demo import make_demo_data, make_segments  # noqa: E402

RUN, N_POINTS, N_CROPS = "approach", 40, 24


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("webui")
    data = root / "data"
    made = make_demo_data(data, run_name=RUN, n_points=N_POINTS, n_crops=N_CROPS)
    srv = ServerProcess(data)
    srv.start()
    srv.tokens = {"A": srv.add_token("A")}
    from skyfix.server.catalogue import open_catalogue
    cat = open_catalogue(data)
    srv.tokens["user"] = cat.add_token("user", None, "alice")[1]
    cat.close()
    # one more segment for A through the real upload API, and a heartbeat over HTTP
    from skyfix.node.uploader import Uploader
    segs = make_segments(root / "spool-http", "A", [time.time() - 600], seed=7)
    up = Uploader(srv.url, srv.tokens["A"], "A", chunk_bytes=4096)
    assert up.upload(segs[0]) == "complete"
    up.heartbeat({"site": "A", "interval_s": 60.0, "queue_length": 2,
                  "disk_free_bytes": 10_000_000_000, "disk_total_bytes": 32_000_000_000,
                  "cpu_temperature_c": 48.0, "clock_offset_s": -0.0021,
                  "clock_synchronized": True, "clock": {"source": "chrony", "stratum": 3}})
    up.close()
    srv.made = made
    yield srv
    srv.stop()
    log = srv.log_path.read_text()
    assert "Traceback" not in log, log[-3000:]


@pytest.fixture(scope="module")
def page(server):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROME_ARGS)
        ctx = browser.new_context(viewport={"width": 1500, "height": 1100})
        pg = ctx.new_page()
        pg.set_default_timeout(15000)
        pg.errors, pg.foreign = [], []
        pg.on("pageerror", lambda e: pg.errors.append(str(e)))
        # the 401s before a token is given are expected; any other console error is not
        pg.on("console", lambda m: pg.errors.append(m.text) if m.type == "error"
              and "status of 401" not in m.text else None)
        pg.on("request", lambda r: pg.foreign.append(r.url) if not (
            r.url.startswith(server.url) or r.url.startswith("data:")
            or r.url.startswith("blob:")) else None)
        pg.goto(server.url + "/#nodes")
        pg.wait_for_selector("body[data-ready='1']")
        yield pg
        browser.close()


def _go(page, hash_):
    page.evaluate("h => { document.body.dataset.ready = ''; location.hash = h; }", hash_)
    page.wait_for_selector("body[data-ready='1']")


def test_without_token_the_page_says_so(page):
    assert page.locator("#node-table tbody tr").count() == 0
    assert "needs a token" in page.inner_text("#message")


def test_nodes_view(server, page):
    page.fill("#token", server.tokens["user"])
    page.click("#token-form button[type=submit]")
    page.wait_for_selector("#node-table tbody tr.node[data-site='C']")
    assert page.inner_text("#who") == "user alice"
    rows = page.locator("#node-table tbody tr.node")
    assert rows.count() == 3
    stale = {r.get_attribute("data-site"): r.get_attribute("data-stale")
             for r in rows.element_handles()}
    assert stale == {"A": "false", "B": "false", "C": "true"}
    c = page.locator("tr.node[data-site='C']")
    assert "stale" in c.get_attribute("class") and "STALE" in c.inner_text()
    a = page.locator("tr.node[data-site='A']")
    assert a.locator("td.queue").inner_text().startswith("2")            # HTTP heartbeat
    assert a.locator("td.offset").inner_text() == "-2.1 ms"
    assert page.locator("tr.node[data-site='B'] td.queue").inner_text().startswith("3")
    # one timeline per site; gaps = segments + 1 within the window (7 segments for A now)
    gaps = {r.get_attribute("data-site"): int(r.get_attribute("data-gaps"))
            for r in page.locator("svg.timeline").element_handles()}
    assert gaps == {"A": 8, "B": 5, "C": 1}
    page.screenshot(path=str(ARTIFACTS / "nodes.png"), full_page=True)


def test_run_view_draws_every_point(server, page):
    _go(page, "#runs")
    assert page.locator("#run-table tr.run-row[data-run='approach']").count() == 1
    assert page.locator("#survey-table tr.survey-row").count() == 1
    _go(page, f"#runs/{RUN}")
    for view in ("#view-3d", "#view-vertical", "#view-horizontal"):
        page.wait_for_selector(f"{view}[data-n-points='{N_POINTS}']")
    assert page.locator("#view-vertical circle.pt").count() == N_POINTS
    assert page.locator("#view-horizontal circle.pt").count() == N_POINTS
    assert page.locator("#view-vertical line.err").count() == N_POINTS        # sigma bars
    assert page.locator("#view-horizontal ellipse.sig").count() == N_POINTS   # sigma ellipses
    assert page.locator("#view-vertical line.site-line").count() == 2         # sites A, B
    assert page.locator("#view-horizontal path.site").count() == 2
    assert page.locator("#view-vertical path.adsb").count() == 1              # ADS-B path
    links = {a.get_attribute("data-file") for a in page.locator("a.dl").element_handles()}
    assert {"trajectory.csv", "trajectory.geojson", "trajectory.kml", "report.html"} <= links
    # the 3D view turns when dragged
    box = page.locator("#view-3d").bounding_box()
    before = page.evaluate("document.querySelector('#view-3d').toDataURL()")
    page.mouse.move(box["x"] + 300, box["y"] + 200)
    page.mouse.down()
    page.mouse.move(box["x"] + 380, box["y"] + 230, steps=4)
    page.mouse.up()
    assert page.evaluate("document.querySelector('#view-3d').toDataURL()") != before
    # a download goes through fetch with the token (the file is not public)
    with page.expect_download() as dl:
        page.click("a.dl[data-file='trajectory.csv']")
    path = dl.value.path()
    assert Path(path).read_bytes() == (server.data_dir / "runs" / RUN /
                                       "trajectory.csv").read_bytes()
    page.screenshot(path=str(ARTIFACTS / "run.png"), full_page=True)


def test_label_ten_crops_by_keyboard(server, page):
    _go(page, f"#label/{RUN}")
    page.wait_for_selector("#crop-grid .crop")
    prog = page.locator("#label-progress")
    assert prog.get_attribute("data-total") == str(N_CROPS)
    assert prog.get_attribute("data-labelled") == "0"
    keys = ["a", "o", "a", "a", "o", "a", "o", "o", "a", "a"]
    page.locator("body").click(position={"x": 5, "y": 300})     # focus off the token field
    assert page.locator("#crop-grid .crop.current").get_attribute("data-index") == "0"
    tiles = [t.get_attribute("data-crop-id") for t in
             page.locator("#crop-grid .crop").element_handles()][:10]
    for key in keys:                 # as fast as a person hammering keys: none may be lost
        page.keyboard.press(key)
    page.wait_for_selector("#label-progress[data-labelled='10']")
    expect = {c: "aircraft" if key == "a" else "other" for c, key in zip(tiles, keys)}
    for c, lab in expect.items():
        assert page.locator(f".crop[data-crop-id='{c}']").get_attribute("data-label") == lab
    # undo the last one, then label it the other way
    last = list(expect)[-1]
    page.keyboard.press("u")
    page.wait_for_selector("#label-progress[data-labelled='9']")
    assert page.locator(f".crop[data-crop-id='{last}']").get_attribute("data-label") == ""
    assert page.locator("#crop-grid .crop.current").get_attribute("data-crop-id") == last
    page.keyboard.press("o")
    page.wait_for_selector("#label-progress[data-labelled='10']")
    expect[last] = "other"
    assert "labelled 10 of 24" in prog.inner_text()
    page.screenshot(path=str(ARTIFACTS / "labelling.png"), full_page=True)
    labels = server.data_dir / "labels"
    on_disk = {}
    for lab in ("aircraft", "other"):
        for f in (labels / lab).glob("*.png"):
            on_disk[f.name] = lab
    assert on_disk == {f"{RUN}__{c}.png": lab for c, lab in expect.items()}
    # the files are the crops themselves
    r = httpx.get(f"{server.url}/api/v1/runs/{RUN}/crops/{last}.png",
                  headers={"Authorization": f"Bearer {server.tokens['user']}"})
    assert (labels / "other" / f"{RUN}__{last}.png").read_bytes() == r.content


def test_page_stayed_offline_and_clean(page):
    assert page.foreign == [], page.foreign
    assert page.errors == [], page.errors
