"""The therapist's screen in headless Chromium, against ``rehab api`` on the real bus with a
simulated device: sign in, see the device, start a demonstration, watch the live plot move
against the model's band, press the protective stop and see the device latched, have a viewer
refused, re-arm as the therapist; the page needs nothing beyond the service, its live plot
keeps a bounded number of points over a simulated 30 minutes, and closing it ends its stream.

Screenshots are written to ``REHAB_SCREENSHOTS`` or the module's tmp dir; their paths are
printed.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from rehab.processes import wait_until
from tests.browser.conftest import DEVICE

pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.timeout(180)]


class Screen:
    """The page as the therapist sees it, through the browser."""

    def __init__(self, driver, url: str, shots: Path | None = None) -> None:
        self.driver, self.url, self.shots = driver, url, shots

    def sign_in(self, token: str) -> None:
        from selenium.webdriver.common.by import By

        self.driver.get(self.url + "/")
        # the tab may still hold a previous user's token: the page then signs in by itself
        self.wait(lambda: self.visible("signin") or self.visible("screen"), 10, "the page")
        if self.visible("screen"):
            self.sign_out()
        self.driver.find_element(By.ID, "token").send_keys(token)
        self.click("signin-button")
        self.wait(lambda: self.visible("screen"), 10, "the screen after signing in")

    def sign_out(self) -> None:
        self.click("signout")
        self.wait(lambda: self.visible("signin"), 5, "the sign-in form")

    def element(self, element_id: str):
        from selenium.webdriver.common.by import By

        return self.driver.find_element(By.ID, element_id)

    def click(self, element_id: str) -> None:
        self.element(element_id).click()

    def type(self, element_id: str, text: str) -> None:
        field = self.element(element_id)
        field.clear()
        field.send_keys(text)

    def visible(self, element_id: str) -> bool:
        return self.element(element_id).is_displayed()

    def message(self) -> str:
        return self.element("message-text").text if self.visible("message") else ""

    def stats(self) -> dict:
        return self.driver.execute_script("return window.rehabScreen.stats()")

    def device(self) -> tuple[str, str]:
        """(state, text) of the device's card."""
        card = self.driver.execute_script(
            "const c = document.querySelector(`.device[data-device='${arguments[0]}']`);"
            "return c ? [c.dataset.state, c.innerText] : null;", DEVICE)
        return tuple(card) if card else ("", "")

    def wait(self, predicate, timeout_s: float, what: str):
        try:
            return wait_until(predicate, timeout_s, what, poll_s=0.05)
        except TimeoutError as exc:
            raise AssertionError(f"{exc}; the page says {self.message()!r}, stats "
                                 f"{self.stats()}, device {self.device()}, band note "
                                 f"{self.element('band-note').text!r}") from None

    def shot(self, name: str) -> Path:
        """A PNG of the whole page (beyond the window's height), its path printed."""
        import base64

        size = self.driver.execute_script(
            "return [document.documentElement.scrollWidth, document.documentElement.scrollHeight]")
        png = self.driver.execute_cdp_cmd("Page.captureScreenshot", {
            "format": "png", "captureBeyondViewport": True,
            "clip": {"x": 0, "y": 0, "width": size[0], "height": size[1], "scale": 1}})
        path = self.shots / f"{name}.png"
        path.write_bytes(base64.b64decode(png["data"]))
        print(f"screenshot: {path}")
        return path


@pytest.fixture
def screen(screen_system, browser, shots):
    return Screen(browser, screen_system.url, shots)


def test_the_therapist_runs_and_stops_a_demonstration_a_viewer_cannot_rearm(screen, screen_system,
                                                                           capsys):
    s = screen
    s.sign_in(screen_system.therapist)
    _, text = s.wait(lambda: (d := s.device())[0] == "idle" and "Hz" in d[1] and d, 10,
                         "the device idle with its loop figures")
    assert "online" in text and "faults: none" in text and "loop" in text

    s.element("new-session").find_element("css selector", "summary").click()  # opens the form
    s.type("new-patient", "P-001")
    s.type("new-therapist", "T-001")
    s.click("create-session")
    s.wait(lambda: "created" in s.element("session-state").text, 10, "the new session")

    s.click("start-demo")
    s.wait(lambda: s.stats()["points"] >= 10, 15, "live points of the demonstration")
    before, t0 = s.stats(), time.monotonic()
    time.sleep(2.0)  # rates are measured over a window
    after, dt = s.stats(), time.monotonic() - t0
    assert after["points"] > before["points"] + 30, (before, after)  # the plot moves
    rate = {k: (after[k] - before[k]) / dt for k in ("events", "frames", "draws")}
    seen = f"{rate['events']:.0f} events/s, {rate['frames']:.0f} frames/s, {rate['draws']:.0f} draws/s"
    # Behaviour, not speed (the rates depend on the machine's load; they are printed): the
    # server decimates the stream to the screen's rate (never above ~50 events/s), and the
    # page redraws on animation frames only when samples came, never more often than frames.
    assert rate["events"] <= 55, f"telemetry not decimated to ~50 Hz: {seen}"
    assert after["draws"] > before["draws"], seen
    assert rate["draws"] <= rate["frames"] + 1, seen
    per_draw_ms = (after["drawMs"] - before["drawMs"]) / max(1, after["draws"] - before["draws"])
    seen += f", {per_draw_ms:.2f} ms a draw"
    print(f"live plot: {seen}")
    s.wait(lambda: s.stats()["band"], 10, "the current model's band drawn")
    assert s.device()[0] == "running"
    with capsys.disabled():
        s.shot("1-live-demonstration")

    s.click("estop")
    _, text = s.wait(lambda: (d := s.device())[0] == "protective_stop" and d, 10,
                         "the device latched")
    assert "PROTECTIVE STOP LATCHED" in text
    assert s.visible("rearm")
    s.wait(lambda: "aborted (estop)" in s.element("trials").text, 15, "the trial aborted")
    with capsys.disabled():
        s.shot("2-protective-stop-latched")

    s.sign_out()
    s.sign_in(screen_system.viewer)
    s.wait(lambda: s.device()[0] == "protective_stop", 10, "the viewer to see the latch")
    s.click("rearm")
    s.wait(lambda: "Re-arm refused (403): role 'viewer' may not rearm" in s.message(), 10,
           "the viewer's re-arm refused in the API's words")
    s.click("start-demo")
    s.wait(lambda: "Start demonstration refused (403): role 'viewer' may not run sessions"
           in s.message(), 10, "the viewer's demonstration refused")
    with capsys.disabled():
        s.shot("3-viewer-refused")
    assert s.device()[0] == "protective_stop"

    s.sign_out()
    s.sign_in(screen_system.therapist)
    s.wait(lambda: s.visible("rearm"), 10, "the re-arm button")
    s.click("rearm")
    s.wait(lambda: s.device()[0] == "idle", 10, "the device re-armed")
    assert f"Re-armed: {DEVICE} is idle." in s.message()
    with capsys.disabled():
        s.shot("4-rearmed")


def test_the_page_needs_nothing_beyond_the_service(screen, screen_system, browser):
    screen.sign_in(screen_system.therapist)
    screen.wait(lambda: screen.stats()["events"] > 10, 10, "telemetry events")
    loaded = browser.execute_script(
        "return performance.getEntriesByType('resource').map(e => e.name)")
    assert loaded and all(u.startswith(screen_system.url + "/") for u in loaded), loaded
    problems = [e["message"] for e in browser.get_log("browser")
                if "Content Security Policy" in e["message"] or "Uncaught" in e["message"]
                or "ERR_NAME_NOT_RESOLVED" in e["message"]]
    assert not problems, problems


def test_the_live_plot_holds_a_bounded_number_of_points_over_30_minutes(screen, screen_system,
                                                                       browser):
    """Thirty minutes of 50 Hz samples through the page's own ingest: the plot keeps at most
    its capacity, and the JS heap does not grow with the samples."""
    screen.sign_in(screen_system.therapist)
    screen.wait(lambda: screen.stats()["events"] > 0, 10, "telemetry events")
    heap = browser.execute_async_script("""
        const done = arguments[arguments.length - 1];
        const feed = (first, n) => { for (let i = first; i < first + n; i++)
            window.rehabScreen.ingest({device_trial_id: 424242, stamp_ns: i * 2e7,
              trial_time_s: i / 50, force_n: [Math.sin(i / 50), 0, 0], assist_force_n: [0.1, 0, 0]}); };
        const used = () => { window.gc(); return performance.memory.usedJSHeapSize; };
        const minute = 50 * 60;
        feed(0, minute);
        requestAnimationFrame(() => {
          const one = used();
          for (let m = 1; m < 30; m++) feed(m * minute, minute);
          requestAnimationFrame(() => { const thirty = used(); done([one, thirty]); });
        });""")
    stats = screen.stats()
    assert stats["events"] >= 30 * 60 * 50 and stats["points"] <= stats["capacity"], stats
    assert heap[1] - heap[0] < 2_000_000, f"the heap grew {heap[1] - heap[0]} bytes"


def test_closing_the_page_ends_its_stream(screen, screen_system, browser):
    """The API holds one stream per token here: while the page streams, the therapist's token
    has no slot left; once the page is gone, the slot is free again."""
    screen.sign_in(screen_system.therapist)
    screen.wait(lambda: screen.stats()["streaming"] and screen.stats()["events"] > 5, 10,
                "the page's stream")
    path = f"/devices/{DEVICE}/telemetry"
    with screen_system.client(screen_system.therapist) as api:
        refused = api.get(path, params={"max_events": 1})
        assert refused.status_code == 429, refused.text
        assert "telemetry streams open (the limit)" in refused.json()["detail"]
        browser.get("about:blank")
        wait_until(lambda: api.get(path, params={"max_events": 1}).status_code == 200, 10,
                   "the closed page's slot to be free")
