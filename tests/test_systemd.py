"""The systemd unit verifies and is hardened (issue 6; score reported by issue 8)."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "rov-companion.service"
ANALYZE = shutil.which("systemd-analyze")


def test_unit_has_required_settings():
    text = UNIT.read_text()
    for line in ["Type=notify", "WatchdogSec=", "Restart=on-failure", "User=rov-companion",
                 "NoNewPrivileges=yes", "ProtectSystem=strict", "PrivateTmp=yes",
                 "ExecStopPost=/opt/rov-companion/venv/bin/rov-companion restore-vehicle",
                 "/etc/rov-companion/companion.yaml"]:
        assert line in text, line


def _local_copy(tmp_path: Path) -> Path:
    unit = tmp_path / "rov-companion.service"
    unit.write_text(UNIT.read_text().replace("/opt/rov-companion/venv/bin/rov-companion", sys.executable))
    return unit


@pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed on this machine")
def test_systemd_analyze_verify(tmp_path):
    unit = _local_copy(tmp_path)
    res = subprocess.run([ANALYZE, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "rov-companion.service" not in res.stderr, res.stderr


@pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed on this machine")
def test_systemd_analyze_security_score(tmp_path):
    unit = _local_copy(tmp_path)
    res = subprocess.run([ANALYZE, "security", "--offline=yes", str(unit)], capture_output=True,
                         text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", res.stdout + res.stderr)
    assert m, res.stdout[-500:]
    assert float(m.group(1)) <= 2.0
