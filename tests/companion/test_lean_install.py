"""The lean install for the Pi (requirements/vehicle.txt, then the project with --no-deps): the
vehicle's path never imports Matplotlib or Rerun, and --rerun without the SDK is one line."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
LAPTOP_ONLY = ("matplotlib", "rerun")


def requirement_names(path: Path) -> list[str]:
    lines = [ln.split("#")[0].strip() for ln in path.read_text().splitlines()]
    return [ln.split(">")[0].split("=")[0].split("<")[0].split("[")[0].strip().lower() for ln in lines if ln]


def test_the_dependencies_are_the_vehicle_and_the_laptop_lists_and_the_vehicle_has_neither_viewer():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert "dependencies" in project["project"]["dynamic"]
    files = project["tool"]["setuptools"]["dynamic"]["dependencies"]["file"]
    assert files == ["requirements/vehicle.txt", "requirements/desktop.txt"]
    vehicle = requirement_names(REPO / files[0])
    laptop = requirement_names(REPO / files[1])
    assert {"pymavlink", "casadi", "fastapi", "uvicorn"} <= set(vehicle)
    assert not [n for n in vehicle if n.startswith(LAPTOP_ONLY)]
    assert set(laptop) == {"rerun-sdk", "matplotlib"}


def test_the_blueos_image_is_the_lean_install():
    text = (REPO / "blueos" / "Dockerfile").read_text()
    assert "COPY requirements /app/requirements" in text
    assert "pip install --no-cache-dir -r /app/requirements/vehicle.txt" in text
    assert "--no-deps /app" in text


VEHICLE_PATH = """
import sys
from companion.service import cli
from companion.service.companion import Companion
from companion.web.app import create_app
from companion.web.server import WebServer
from companion.service.settings import load_companion_config
cfg = load_companion_config("companion.yaml")
Companion(cfg, stay_up_on_refusal=True)
for argv in (["--help"], ["run", "--help"]):
    try:
        cli.build_parser().parse_args(argv)
    except SystemExit:
        pass
print(" ".join(sorted({m.split(".")[0] for m in sys.modules})))
"""


@pytest.mark.integration
def test_the_vehicle_path_imports_neither_matplotlib_nor_rerun():
    r = subprocess.run([sys.executable, "-c", VEHICLE_PATH], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    top = r.stdout.split("\n")[-2].split()
    assert "companion" in top and "fastapi" in top
    assert not [m for m in top if m.startswith(LAPTOP_ONLY)], top


NO_RERUN = """
import sys
sys.modules["rerun"] = None          # as in the lean install: import rerun raises ImportError
from companion.service.cli import main
sys.exit(main(["run", "--rerun", "spawn", "--connect", "tcp:127.0.0.1:9", "--duration", "1"]))
"""


@pytest.mark.integration
def test_rerun_without_the_sdk_is_one_line_and_status_2():
    r = subprocess.run([sys.executable, "-c", NO_RERUN], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Rerun SDK is not installed" in lines[0] and "Traceback" not in r.stderr
