"""The configuration file: the example documents every key, and bad input is one clear line."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from evls.config import Config, ConfigError, load_config, parse_config

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "config.example.toml"


def _keys(model: type) -> dict[str, list[str]]:
    return {
        section: list(field.annotation.model_fields)  # type: ignore[union-attr]
        for section, field in model.model_fields.items()  # type: ignore[attr-defined]
    }


def test_example_loads_to_the_defaults() -> None:
    assert load_config(EXAMPLE) == Config()


def test_example_documents_every_key_with_a_comment() -> None:
    text = EXAMPLE.read_text()
    data = tomllib.loads(text)
    for section, keys in _keys(Config).items():
        assert section in data, f"[{section}] missing from config.example.toml"
        assert sorted(data[section]) == sorted(keys), f"[{section}] keys differ"
    for line in text.splitlines():
        if re.match(r"^\w+\s*=", line):
            assert "#" in line, f"no comment on: {line}"


def test_partial_file_is_valid(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[vehicle]\nled_red = [0.2, 0.0, 0.1]\n[sonar]\nmount_xyz = [0.1, 0, -0.05]\n"
                 "[water]\ndensity_kg_m3 = 1029\n")
    cfg = load_config(p)
    assert cfg.vehicle.led_red == (0.2, 0.0, 0.1)
    assert cfg.sonar.mount_xyz == (0.1, 0.0, -0.05)
    assert cfg.water.density_kg_m3 == 1029
    assert cfg.camera == Config().camera


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        ({"sonar": {"range_m": 7}}, "[sonar] range_m"),
        ({"sonar": {"step_deg": 0.5}}, "[sonar] step_deg"),
        ({"sonar": {"frequency_khz": 2252}}, "[sonar] frequency_khz"),
        ({"sonar": {"start_gain_db": 41}}, "[sonar] start_gain_db"),
        ({"sonar": {"sector_deg": 100}}, "[sonar] sector_deg"),
        ({"sonar": {"rnage_m": 5}}, "[sonar] rnage_m: unknown key"),
        ({"vehicel": {}}, "'vehicel': unknown key"),
        ({"water": {"density_kg_m3": "salty"}}, "[water] density_kg_m3"),
        ({"camera": {"source": "usb"}}, "[camera] source"),
        ({"pose": {"method": "magic"}}, "[pose] method"),
        ({"vehicle": {"led_red": [1, 2]}}, "[vehicle] led_red"),
    ],
)
def test_bad_values_name_the_key(data: dict, expected: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_config(data, "c.toml")
    msg = str(exc.value)
    assert expected in msg
    assert "\n" not in msg


def test_missing_and_broken_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sonar\nrange_m = 5\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_cli_config_error_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "c.toml"
    bad.write_text("[sonar]\nrange_m = 7\n")
    r = subprocess.run([sys.executable, "-m", "evls", "run", "--config", str(bad)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "range_m" in lines[0], r.stderr
