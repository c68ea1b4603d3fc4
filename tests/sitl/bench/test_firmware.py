"""``rov-bench ardusub``: argument errors always; the short run against the real ArduSub SITL
only where its binary is (../shared/ardusub-sitl/ardusub beside the repository) and ``ip netns``
works (root). The repository never needs the binary."""

import json
import os
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration   # drives the emulator, a subprocess or a simulation

ROOT = Path(__file__).resolve().parents[3]
BINARY = (ROOT / ".." / "shared" / "ardusub-sitl" / "ardusub").resolve()


def bench(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitl.bench.cli", "ardusub", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def one_line_error(r: subprocess.CompletedProcess, *words: str) -> None:
    assert r.returncode == 2, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("rov-bench ardusub: error:"), lines
    for w in words:
        assert w in lines[0], lines
    assert not r.stdout.strip()


def test_without_a_binary_one_line_exit_2():
    one_line_error(bench(), "--binary")


def test_missing_binary_file_one_line_exit_2(tmp_path):
    one_line_error(bench("--binary", str(tmp_path / "ardusub")), "no such file")


def test_binary_not_executable_one_line_exit_2(tmp_path):
    f = tmp_path / "ardusub"
    f.write_text("")
    f.chmod(0o644)
    one_line_error(bench("--binary", str(f)), "not executable")


def test_missing_run_script_one_line_exit_2(tmp_path):
    f = tmp_path / "ardusub"
    f.write_text("#!/bin/sh\nexit 1\n")     # never run: the missing run.sh is found first
    f.chmod(0o755)
    r = bench("--binary", str(f))
    assert r.returncode == 2, r
    assert len(r.stderr.strip().splitlines()) == 1 and "run.sh" in r.stderr, r.stderr
    r = bench("--binary", str(f), "--run-script", str(tmp_path / "run.sh"))
    one_line_error(r, "--run-script", "no such file")


def test_bad_numbers_one_line_exit_2(tmp_path):
    f = tmp_path / "ardusub"
    f.write_text("")
    f.chmod(0o755)
    one_line_error(bench("--binary", str(f), "--flight", "1"), "--flight")
    one_line_error(bench("--binary", str(f), "--headings", "x"), "--headings")
    one_line_error(bench("--binary", str(f), "--signing-ahead", "-5"), "--signing-ahead")


def _netns_reason() -> str | None:
    if not BINARY.is_file():
        return f"no ArduSub SITL binary at {BINARY}"
    if shutil.which("ip") is None or os.geteuid() != 0:
        return f"ip netns (root) needed to run the ArduSub SITL binary {BINARY}"
    if subprocess.run(["ip", "netns", "list"], capture_output=True).returncode != 0:
        return f"ip netns does not work here (needed for the ArduSub SITL binary {BINARY})"
    return None


@pytest.mark.skipif(_netns_reason() is not None, reason=str(_netns_reason()))
def test_quick_run_against_the_real_firmware(tmp_path):
    out = tmp_path / "ardusub.json"
    t = time.monotonic()
    r = bench("--binary", str(BINARY), "--quick", "--json", str(out), timeout=300)
    wall = time.monotonic() - t
    assert out.is_file(), r.stdout + r.stderr
    res = json.loads(out.read_text())
    rows = {row["scenario"]: row for row in res["rows"]}
    assert set(rows) == {"preflight", "engage heading +0", "pilot_release", "stick_takeover",
                         "kill_restore"}, rows
    failed = {k: v.get("note") for k, v in rows.items() if not v["passed"]}
    assert not failed, failed
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert rows["pilot_release"]["mode_at_restore"] == "MANUAL armed"
    # the pilot's joystick (MANUAL_CONTROL -> channel 5 in RC_CHANNELS) takes over
    assert "pilot stick input" in rows["stick_takeover"]["details"]["release_line"]
    assert rows["stick_takeover"]["mode_at_restore"] == "MANUAL armed"
    assert rows["kill_restore"]["mode_at_restore"] in ("MANUAL armed", "MANUAL disarmed")
    assert wall < 240, wall
    # nothing left behind: the bench's namespace is gone
    names = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert res["namespace"] not in names.split(), names


@pytest.mark.skipif(_netns_reason() is not None, reason=str(_netns_reason()))
def test_a_signed_link_with_the_topside_clock_10_min_fast_on_the_real_firmware(tmp_path):
    """Issue 23.2 on ArduSub 4.7 SITL: the topside turns signing on (SETUP_SIGNING) with its clock
    10 min fast, so ArduPilot's signing timestamp, shared by every link, runs 10 min ahead of
    the companion's clock. The companion, on a link whose frames ArduPilot checks (SERIAL2),
    opens its stream 10 min "behind", past ArduPilot's 1-minute rule for a new stream; it
    catches up at the vehicle's first signed frame. The quick run then passes as unsigned,
    restore-vehicle included, with no frame refused on either side."""
    out = tmp_path / "ardusub.json"
    r = bench("--binary", str(BINARY), "--quick", "--signing-ahead", "600", "--json", str(out), timeout=300)
    assert out.is_file(), r.stdout + r.stderr
    res = json.loads(out.read_text())
    failed = {row["scenario"]: row.get("note") for row in res["rows"] if not row["passed"]}
    assert not failed, failed
    assert len(res["rows"]) == 5 and r.returncode == 0
    ahead = [ln for ln in r.stdout.splitlines() if "signing on (SETUP_SIGNING from the topside)" in ln]
    assert ahead and 590 <= float(ahead[0].split("runs ")[1].split(" s")[0]) <= 700, ahead
    log = Path(res["rows"][0]["log"]).read_text()
    assert "signing on (key file" in log
    ends = [ln for ln in log.splitlines() if "wrongly signed refused" in ln]
    assert ends and all("0 unsigned and 0 wrongly signed refused" in ln for ln in ends), ends


@pytest.mark.skipif(_netns_reason() is not None, reason=str(_netns_reason()))
def test_the_uploaded_mission_on_the_real_firmware(tmp_path):
    """Issue 25, item 7: a 6-waypoint mission (a spline leg, a loiter, a speed change) uploaded
    to ArduSub 4.7 SITL as QGroundControl does is downloaded and flown in GUIDED, each waypoint
    reached in order and told to the GCS, with no release; a re-upload mid-flight releases; an
    unsupported item is refused before engage."""
    want = [f"waypoint {k}/6 reached" for k in range(1, 7)] + ["mission complete"]
    for attempt in (1, 2):
        # The firmware runs in real time beside the suite on a 2-core machine. Of five runs here,
        # one missed the last STATUSTEXT (the bench read the texts as the companion logged the end;
        # it now waits for it) and one more failed with its cause not captured. A second run is
        # allowed; the first failure is reported as a warning (in the test summary), not hidden.
        out = tmp_path / f"ardusub{attempt}.json"
        r = bench("--binary", str(BINARY), "--scenarios", "preflight", "autopilot", "autopilot_reupload",
                  "autopilot_refused", "--json", str(out), timeout=420)
        assert out.is_file(), r.stdout + r.stderr
        rows = {row["scenario"]: row for row in json.loads(out.read_text())["rows"]}
        failed = {k: v.get("note") for k, v in rows.items() if not v["passed"]}
        told = rows["autopilot"]["details"]["told_gcs"]
        if not failed and told == want:
            break
        if attempt == 1:
            warnings.warn(f"the uploaded mission on the real firmware, first run: {failed or told}")
    assert not failed, failed
    assert told == want, told
    assert "mission changed on the vehicle" in rows["autopilot_reupload"]["note"]
    assert "NAV_LAND" in rows["autopilot_refused"]["note"]


def test_a_companion_that_leaves_active_and_comes_back_has_resumed_by_itself():
    """The bench's judgement of "must not re-engage by itself": the ACTIVE status a process
    woken from SIGSTOP prints before its next tick releases is not a resume; ACTIVE after
    RELEASING / STANDBY is."""
    from sitl.bench.firmware.driver import CompanionProc

    c = CompanionProc.__new__(CompanionProc)     # no process: the lines alone
    stale = ["ACTIVE    armed GUIDED", "supervisor: ACTIVE -> RELEASING (companion stalled)",
             "RELEASING armed MANUAL", "FAILSAFE  armed MANUAL", "STANDBY   armed MANUAL"]
    c.lines = [(10.0 + 0.2 * i, line) for i, line in enumerate(["ACTIVE    armed GUIDED"] + stale)]
    assert not c.resumed_since(10.0)
    c.lines.append((12.0, "ACTIVE    armed GUIDED"))
    assert c.resumed_since(10.0)
    assert not c.resumed_since(12.5)
