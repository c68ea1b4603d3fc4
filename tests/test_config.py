"""Bad vehicle configs stop with one line naming file, field and allowed range."""

import re
from pathlib import Path

import pytest
import yaml

from companion.config import ConfigError, config_dir
from companion.model import load_vehicle
from companion.reference import load_trajectory
from sitl.disturbances import load_condition

SHIPPED = config_dir() / "vehicle" / "bluerov2_heavy.yaml"


def write_variant(tmp_path: Path, mutate) -> Path:
    data = yaml.safe_load(SHIPPED.read_text())
    mutate(data)
    p = tmp_path / "vehicle.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def one_line_error(path: Path) -> str:
    with pytest.raises(ConfigError) as info:
        load_vehicle(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(path) in msg
    return msg


def test_shipped_config_loads():
    v = load_vehicle()
    assert v.m == 11.5
    assert v.quadratic_damping == (-18.18, -21.66, -36.99, -1.55, -1.55, -1.55)
    assert v.W == pytest.approx(11.5 * 9.81) and v.B == pytest.approx(v.W)
    assert v.r_b == (0.0, 0.0, -0.02)


def test_missing_field(tmp_path):
    p = write_variant(tmp_path, lambda d: d["linear_damping"].pop("Zw"))
    msg = one_line_error(p)
    assert "linear_damping.Zw" in msg and "missing" in msg


def test_non_number(tmp_path):
    p = write_variant(tmp_path, lambda d: d["rigid_body"].__setitem__("m", "heavy"))
    msg = one_line_error(p)
    assert "rigid_body.m" in msg and re.search(r"\[0\.1, 1000\]", msg)


def test_wrong_sign_damping(tmp_path):
    # the paper's own typo: +21.66
    p = write_variant(tmp_path, lambda d: d["quadratic_damping"].__setitem__("Yvv", 21.66))
    msg = one_line_error(p)
    assert "quadratic_damping.Yvv" in msg and "[-1000, 0]" in msg


def test_out_of_range(tmp_path):
    p = write_variant(tmp_path, lambda d: d["restoring"].__setitem__("g", 98.1))
    msg = one_line_error(p)
    assert "restoring.g" in msg and "[9.7, 9.9]" in msg


def test_bad_vector_and_unknown_field(tmp_path):
    p = write_variant(tmp_path, lambda d: d["restoring"].__setitem__("r_b", [0, 0]))
    assert "restoring.r_b" in one_line_error(p)
    p = write_variant(tmp_path, lambda d: d["added_mass"].__setitem__("Xuu", -1.0))
    assert "added_mass.Xuu" in one_line_error(p)


def test_nan_and_bool_rejected(tmp_path):
    p = write_variant(tmp_path, lambda d: d["rigid_body"].__setitem__("Ix", float("nan")))
    assert "rigid_body.Ix" in one_line_error(p)
    p = write_variant(tmp_path, lambda d: d["rigid_body"].__setitem__("Iy", True))
    assert "rigid_body.Iy" in one_line_error(p)


def test_broken_yaml_and_missing_file(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("rigid_body: {m: 11.5\n  Ix: [\n")
    msg = one_line_error(p)
    assert "invalid YAML" in msg
    with pytest.raises(ConfigError, match="file not found"):
        load_vehicle(tmp_path / "nope.yaml")


def test_unknown_scenario_names():
    with pytest.raises(ConfigError, match=r"unknown trajectory 'circle' \(known: sine, helix"):
        load_trajectory("circle")
    with pytest.raises(ConfigError, match=r"unknown condition 'storm'"):
        load_condition("storm")


def test_alias_bomb_error_stays_short(tmp_path):
    """Nested YAML aliases must not turn an error message into hundreds of megabytes."""
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n"
    for i, name in enumerate("bcdefgh"):
        prev = "abcdefgh"[i]
        bomb += f"{name}: &{name} [*{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}]\n"
    bomb += "rigid_body: *h\n"
    p = tmp_path / "bomb.yaml"
    p.write_text(bomb)
    with pytest.raises(ConfigError) as info:
        load_vehicle(p)
    assert len(str(info.value)) < 500
