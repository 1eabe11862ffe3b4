"""End to end in a real headless Chromium (Debian's, at /usr/bin/chromium; no browser is downloaded):
open an episode, paint an index-finger interval on the timeline, save, find the new artifact."""

from __future__ import annotations

import os
import threading
import urllib.request

import numpy as np
import pytest

from tests.test_annotator import build_store

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]

pytestmark = pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"no Chromium at {CHROMIUM} (Debian package 'chromium')")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    from dppipe.annotate.server import make_server

    store, props = build_store(tmp_path_factory.mktemp("browser"), episodes=("ep0", "ep1"), n_frames=40, size=(160, 96))
    srv = make_server(store)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    yield srv, store, props
    srv.shutdown()
    srv.server_close()


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


def test_paint_index_interval_and_save(served, browser):
    srv, store, props = served
    page = browser.new_page(viewport={"width": 1100, "height": 800})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)  # e.g. CSP violations
    page.goto(srv.url + "#ep0")
    page.wait_for_selector("body[data-ready='ep0']", state="attached", timeout=20000)  # selectors: the page's CSP forbids eval
    assert page.locator("#ep-state").inner_text() == "proposed"
    assert page.locator("#episode-list li").count() == 2
    T = page.evaluate("window.dppAnnot.S.T")
    assert T == 40
    # the proposal's index contact (frames 13..26) is shown; paint frames 2..8 on the index row (row 1)
    geo = page.evaluate("window.dppAnnot.geometry()")
    box = page.locator("#timeline").bounding_box()
    sx = box["width"] / page.evaluate("document.getElementById('timeline').width")
    sy = box["height"] / page.evaluate("document.getElementById('timeline').height")

    def at(frame, row):
        x = box["x"] + (geo["labelW"] + (frame + 0.5) * geo["colW"]) * sx
        y = box["y"] + (geo["axisH"] + (row + 0.5) * geo["rowH"]) * sy
        return x, y

    page.mouse.move(*at(2, 1))
    page.mouse.down()
    page.mouse.move(*at(5, 1), steps=3)
    page.mouse.move(*at(8, 1), steps=3)
    page.mouse.up()
    painted = page.evaluate("window.dppAnnot.toIntervals(window.dppAnnot.S.labels, window.dppAnnot.S.T)")
    assert painted["index"][0] == [2, 9]
    # keyboard: step to frame 30, toggle the middle finger there, undo it again
    page.keyboard.press("Home")
    page.keyboard.press("Shift+ArrowRight")
    page.keyboard.press("Shift+ArrowRight")
    page.keyboard.press("Shift+ArrowRight")
    assert page.evaluate("window.dppAnnot.S.frame") == 30
    page.keyboard.press("3")
    page.keyboard.press("c")
    assert page.evaluate("window.dppAnnot.S.labels[30 * 5 + 2]") == 1
    page.keyboard.press("Control+z")
    assert page.evaluate("window.dppAnnot.S.labels[30 * 5 + 2]") == 0
    # play for a moment from frame 0, then pause: the frame moved on and stays put
    page.keyboard.press("Home")
    page.keyboard.press(" ")
    page.wait_for_timeout(400)
    page.keyboard.press(" ")
    played = page.evaluate("window.dppAnnot.S.frame")
    assert played > 0 and not page.evaluate("window.dppAnnot.S.playing")
    page.wait_for_timeout(150)
    assert page.evaluate("window.dppAnnot.S.frame") == played
    page.locator("#save").click()
    page.wait_for_selector("body[data-saved-key]", state="attached", timeout=20000)
    key = page.evaluate("document.body.dataset.savedKey")
    assert page.locator("#ep-state").inner_text() == "reviewed"

    art = store.open("contact_annotate", key)
    c = art.array("contacts")
    assert art.attrs["origin"] == "manual" and art.manifest.derived["proposal"] == props["ep0"]
    assert c[2:9, 1].all() and not c[:2, 1].any()
    proposal = store.open("contact_annotate", props["ep0"]).array("contacts")
    expected = proposal.copy()
    expected[2:9, 1] = 1
    np.testing.assert_array_equal(c, expected)
    assert store.exists("contact_annotate", props["ep0"])  # the proposal stays

    # Enter = accept and next: ep1 opens, and gets reviewed with the proposal's labels unchanged
    page.keyboard.press("Enter")
    page.wait_for_selector("body[data-ready='ep1']", state="attached", timeout=20000)
    page.keyboard.press("Enter")
    page.wait_for_selector("#episode-list li:nth-child(2) .badge.reviewed", timeout=20000)
    assert page.locator("#episode-list .badge.reviewed").count() == 2
    assert not errors, errors


def test_traversal_from_outside_the_page_gets_4xx(served):
    srv, _, _ = served
    for path in ("/static/../../../../etc/passwd", "/api/episodes/..%2F..%2Fetc%2Fpasswd", "/static/%2e%2e%2fdata.py"):
        req = urllib.request.Request(srv.url.rstrip("/") + path)
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(req, timeout=10)
        assert 400 <= exc.value.code < 500


def test_drop_and_give_a_whole_finger_in_a_grasp(served, browser):
    """D drops the selected finger from the grasp under the cursor, G gives it the whole grasp: the
    correction a proposal needs most (it proposes every finger in every grasp)."""
    srv, store, props = served
    proposal = store.open("contact_annotate", props["ep1"]).array("contacts")
    on = np.flatnonzero(proposal.any(1))
    a, b = int(on[0]), int(on[-1]) + 1  # the fixture's one grasp
    assert proposal[a:b, 0].all() and not proposal[:, 3].any()  # the thumb takes part, the ring does not
    page = browser.new_page(viewport={"width": 1100, "height": 800})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(srv.url + "#ep1")
    page.wait_for_selector("body[data-ready='ep1']", state="attached", timeout=20000)
    assert page.evaluate(f"window.dppAnnot.graspAt(window.dppAnnot.S.labels, {a + 2})") == [a, b]
    assert page.evaluate("window.dppAnnot.graspAt(window.dppAnnot.S.labels, 0)") == [a, b]  # the nearest one
    page.keyboard.press("Home")
    for _ in range((a + b) // 2):
        page.keyboard.press("ArrowRight")
    page.keyboard.press("1")
    page.keyboard.press("d")
    page.keyboard.press("4")
    page.keyboard.press("g")
    page.keyboard.press("Control+z")  # undo the ring, then give it again
    assert page.evaluate(f"window.dppAnnot.S.labels[{a} * 5 + 3]") == 0
    page.keyboard.press("g")
    page.keyboard.press("Control+s")
    page.wait_for_selector("body[data-saved-key]", state="attached", timeout=20000)
    c = store.open("contact_annotate", page.evaluate("document.body.dataset.savedKey")).array("contacts")
    expected = proposal.copy()
    expected[a:b, 0] = 0
    expected[a:b, 3] = 1
    np.testing.assert_array_equal(c, expected)
    assert not errors, errors
