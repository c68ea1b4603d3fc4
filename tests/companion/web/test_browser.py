"""The page in a real browser (Debian's headless Chromium, driven by Playwright) against a real
``rov-companion run`` flying ``rov-sitl`` in real time: STANDBY, then ACTIVE once the pilot engages
(GUIDED); the plot updates; Release gives neutral at the emulator's SERVO_OUTPUT_RAW within 0.3 s,
then MANUAL; a mission change without the token is refused.

Needs /usr/bin/chromium (``apt-get install chromium``; .ci/run installs it). No browser is
downloaded: Playwright drives that executable. A screenshot of the engaged page is saved as
``page.png`` in the test's folder, or in ``$ROV_SCREENSHOT_DIR`` when set.
"""

import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from companion.config import config_dir
from sitl.harness.clients import MavClient, running_emulator, topside
from sitl.harness.lockstep import DEEP_START

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"]
TOKEN = "browser-test-token-0123"
GUIDED, MANUAL = 4, 19

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not Path(CHROMIUM).exists() and not os.environ.get("CI"),
                                 reason=f"{CHROMIUM} missing (apt-get install chromium); CI installs it")]


def write_config(tmp_path: Path) -> Path:
    """The shipped config with an absolute vehicle and controller, any free web port and a token."""
    cfg = tmp_path / "companion.yaml"
    cfg.write_text(f"vehicle: {config_dir() / 'vehicle' / 'bluerov2_heavy.yaml'}\n"
                   f"controller: {{file: {config_dir() / 'controller.yaml'}}}\n"
                   f"web: {{port: 0, token: {TOKEN}}}\n")
    return cfg


class ServoWatch:
    """SERVO_OUTPUT_RAW from the emulator at 50 Hz, each with its arrival time (own client, own port)."""

    def __init__(self, port: int) -> None:
        self.client = MavClient(port, source_system=251, source_component=1)
        self.client.set_message_interval(36, 50)          # SERVO_OUTPUT_RAW
        self.samples: list[tuple[float, list[int]]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            m = self.client.conn.recv_match(type="SERVO_OUTPUT_RAW", blocking=True, timeout=0.1)
            if m is not None and m.get_srcSystem() == 1:
                self.samples.append((time.monotonic(), [getattr(m, f"servo{i}_raw") for i in range(1, 9)]))

    def first_neutral_after(self, t0: float, timeout: float = 5.0) -> float:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, pwm in list(self.samples):
                if t >= t0 and all(p == 1500 for p in pwm):
                    return t
            self.thread.join(0.01)                      # a bounded wait for more samples
        raise AssertionError("no neutral SERVO_OUTPUT_RAW after the click")

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.client.close()


def test_the_page_in_a_browser_follows_a_flight_and_releases_it(tmp_path):
    from playwright.sync_api import expect, sync_playwright

    with running_emulator(params={"FS_PILOT_INPUT": 0}, x0=DEEP_START,
                          listen=["tcp:127.0.0.1:0", "tcp:127.0.0.1:0"]) as emu, \
            MavClient(emu.ports[0], source_system=250) as pilot, topside(emu.ports[1]):
        watch = ServoWatch(emu.ports[1])
        proc = subprocess.Popen([sys.executable, "-m", "companion.service.cli", "run", "--config",
                                 str(write_config(tmp_path)), "--connect", f"tcp:127.0.0.1:{emu.ports[0]}",
                                 "--status-period", "0"], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        lines: list[str] = []
        url: dict[str, str] = {}
        ready = threading.Event()

        def read() -> None:
            for line in proc.stderr:
                lines.append(line)
                m = re.search(r"web page on (http://127\.0\.0\.1:\d+/)", line)
                if m:
                    url["page"] = m.group(1)
                    ready.set()

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            assert ready.wait(90), "".join(lines)[-3000:]
            with sync_playwright() as p:
                ctx = p.chromium.launch_persistent_context(
                    str(tmp_path / "profile"), executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS,
                    viewport={"width": 1280, "height": 900})
                try:
                    page = ctx.new_page()
                    page.goto(url["page"])
                    expect(page.locator("#supervisor")).to_have_text("STANDBY", timeout=30_000)
                    expect(page.locator("#link")).to_have_text("live")
                    # the pilot arms and engages from the GCS
                    assert pilot.arm().result == 0
                    pilot.set_mode(GUIDED)
                    expect(page.locator("#supervisor")).to_have_text("ACTIVE", timeout=20_000)
                    expect(page.locator("#vehicle-mode")).to_have_text("GUIDED")
                    plot = page.locator("#plot")
                    points = int(plot.get_attribute("data-points"))
                    draws = int(plot.get_attribute("data-draws"))
                    page.wait_for_function(
                        f"Number(document.getElementById('plot').dataset.points) >= {points + 5}",
                        timeout=10_000)
                    assert int(plot.get_attribute("data-draws")) > draws + 5
                    # the error needs the mission's reference: it shows once the mission starts
                    expect(page.locator("#error")).to_contain_text(" m", timeout=10_000)
                    expect(page.locator("#pwm .bar")).to_have_count(8)
                    shot = Path(os.environ.get("ROV_SCREENSHOT_DIR") or tmp_path)
                    shot.mkdir(parents=True, exist_ok=True)
                    page.screenshot(path=str(shot / "page.png"), full_page=True)
                    assert not all(p == 1500 for p in watch.samples[-1][1])      # thrusting
                    # Release: neutral at the vehicle within 0.3 s of the click
                    t_click = time.monotonic()
                    page.click("#release")
                    t_neutral = watch.first_neutral_after(t_click)
                    assert t_neutral - t_click <= 0.3, t_neutral - t_click
                    expect(page.locator("#vehicle-mode")).to_have_text("MANUAL", timeout=10_000)
                    expect(page.locator("#supervisor")).to_have_text("STANDBY", timeout=10_000)
                    expect(page.locator("#releases")).to_contain_text("released from the web page")
                    assert emu.snapshot().mode == MANUAL
                    # a mission change without the token, then with a wrong one: refused
                    page.select_option("#trajectory", "helix")
                    page.click("#apply")
                    expect(page.locator("#settings-result")).to_contain_text("Refused (401)")
                    page.fill("#token", "not-the-right-token")
                    page.click("#apply")
                    expect(page.locator("#settings-result")).to_contain_text("Refused (403)")
                    page.fill("#token", TOKEN)
                    page.click("#apply")
                    expect(page.locator("#settings-result")).to_contain_text("Mission: applied")
                    if os.environ.get("ROV_SCREENSHOT_DIR"):
                        page.screenshot(path=str(shot / "page-released.png"), full_page=True)
                finally:
                    ctx.close()
        except AssertionError as exc:     # the service's own account, for a failure in CI
            raise AssertionError(f"{exc}\n--- the service's log ---\n{''.join(lines)[-4000:]}") from exc
        finally:
            watch.close()
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
            reader.join(timeout=10)
        err = "".join(lines)
        assert proc.returncode == 0, err[-3000:]
        assert "Traceback" not in err, err[-3000:]
        # the flight was the controller's until the Release (CI once saw it fail at engage: the
        # filter moved x by 11 m on the first attitude sample; companion.estimation.kalman)
        assert "controller failure" not in err and "solver status" not in err, err[-3000:]
        assert "Release pressed by 127.0.0.1" in err and "settings changed from the web page" in err


def test_chromium_is_debians_package_not_a_download():
    assert shutil.which("chromium") == CHROMIUM or Path(CHROMIUM).exists()
