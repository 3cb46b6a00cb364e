"""Config and file faults (issue 7, item 4): every wrong key, type and value, every missing or
unreadable file gives its one clear line and exit code 2; a truncated or partly corrupt dive
folder replays what is readable and reports what was not."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from evls.cli import main
from evls.divefiles import read_camera_csv
from evls.outputs import read_poses_csv

pytestmark = pytest.mark.timeout(300)

CALIB = Path(__file__).resolve().parents[1] / "calib"

# (what the config file holds, text the one error line must contain). Written as TOML text, as
# an operator would mistype it.
CONFIG_CASES = [
    ("[sonar]\nrnage_m = 5\n", "[sonar] rnage_m: unknown key"),
    ("[vehicel]\nled_red = [0, 0, 0]\n", "'vehicel': unknown key"),
    ("verbose = true\n", "'verbose': unknown key"),
    ("[water]\ndensity_kg_m3 = \"salty\"\n", "[water] density_kg_m3"),
    ("[viewer]\nport = \"eighty\"\n", "[viewer] port"),
    ("[record]\nenabled = 3\n", "[record] enabled"),
    ("[vehicle]\nled_red = [0.1, 0.0]\n", "[vehicle] led_red"),
    ("camera = 5\n", "[camera]"),
    ("[sonar]\nrange_m = 7\n", "[sonar] range_m"),
    ("[sonar]\nstep_deg = 0.5\n", "[sonar] step_deg"),
    ("[sonar]\ntimeout_s = 0\n", "[sonar] timeout_s"),
    ("[viewer]\nport = 70000\n", "[viewer] port"),
    ("[camera]\nfps = -15\n", "[camera] fps"),
    ("[camera]\nsource = \"usb\"\n", "[camera] source"),
    ("[pose]\nmethod = \"magic\"\n", "[pose] method"),
    ("[record]\ncheckpoint_s = -1\n", "[record] checkpoint_s"),
    ("[sonar\nrange_m = 5\n", "not valid TOML"),
    ("[sonar]\nrange_m = 5\nrange_m = 6\n", "not valid TOML"),
]


def _run_cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    rc = main(list(args))
    return rc, capsys.readouterr().err


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize(("text", "expected"), CONFIG_CASES)
def test_a_bad_config_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             text: str, expected: str) -> None:
    cfg = tmp_path / "evls.toml"
    cfg.write_text(text)
    for command in (["run", "--config", str(cfg)],
                    ["replay", str(tmp_path), "--calib", str(tmp_path), "--config", str(cfg),
                     "--out", str(tmp_path / "out")]):
        rc, err = _run_cli(capsys, *command)
        assert rc == 2, err
        line = _one_line(err)
        assert expected in line and str(cfg) in line, line
    assert not (tmp_path / "out").exists()  # nothing started


def _files(tmp: Path) -> dict[str, list[str]]:
    """Missing and unreadable inputs → the arguments that name them."""
    (tmp / "binary.toml").write_bytes(b"\xff\xfe\x00[sonar]\n")
    (tmp / "nocalib.toml").write_text(f'[calibration]\ndir = "{tmp / "no-calib"}"\n')
    (tmp / "empty-calib").mkdir()
    (tmp / "emptycalib.toml").write_text(f'[calibration]\ndir = "{tmp / "empty-calib"}"\n')
    (tmp / "empty-dive").mkdir()
    return {
        "config file not found": ["run", "--config", str(tmp / "nope.toml")],
        "cannot read config file (Is a directory)": ["run", "--config", str(tmp)],
        "not a text file": ["run", "--config", str(tmp / "binary.toml")],
        "calibration folder not found": ["run", "--config", str(tmp / "nocalib.toml")],
        "lens.toml": ["run", "--config", str(tmp / "emptycalib.toml")],
        "dive folder not found": ["replay", str(tmp / "no-dive"), "--calib", str(tmp),
                                  "--out", str(tmp / "o")],
        "no camera, serial.log or sonar.bin": ["replay", str(tmp / "empty-dive"), "--calib",
                                               str(CALIB), "--out", str(tmp / "o")],
        "emulate: error": ["emulate", str(tmp / "no-dive")],
    }


def test_missing_and_unreadable_files_are_one_line_and_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for expected, args in _files(tmp_path).items():
        rc, err = _run_cli(capsys, *args)
        assert rc == 2, (args, err)
        line = _one_line(err)
        assert expected in line, (expected, line)


def test_the_console_script_agrees(tmp_path: Path) -> None:
    # Once through a real process: stdout stays clean, stderr is the one line.
    r = subprocess.run([sys.executable, "-m", "evls", "run", "--config",
                        str(tmp_path / "nope.toml")], capture_output=True, text=True)
    assert r.returncode == 2 and r.stdout == ""
    assert _one_line(r.stderr).endswith("config file not found")


# --------------------------------------------------------------------------- a damaged dive


def _damage(dive: Path) -> dict[str, int]:
    """Cut and corrupt every file of a dive as a crash or a bad disk would; returns what was
    done (the numbers the replay must report)."""
    csv = dive / "camera.csv"
    rows = csv.read_text().splitlines()
    n_frames = len(rows) - 1
    rows[11] = "eleven,??"  # frame 10: a corrupt row
    csv.write_text("\n".join(rows[:-1]) + "\n" + rows[-1][:3])  # and the last row cut short
    video = dive / "camera.avi"
    data = video.read_bytes()
    video.write_bytes(data[: int(len(data) * 0.8)])  # the video cut mid-frame
    serial = dive / "serial.log"
    lines = serial.read_bytes().split(b"\n")
    lines[40:40] = [b"not-a-time $PAVXD,1,2", b"\x00\x01\x02"]
    serial.write_bytes(b"\n".join(lines)[:-30])  # two bad rows, and the tail cut mid-line
    sonar = dive / "sonar.bin"
    blob = sonar.read_bytes()
    sonar.write_bytes(blob[: len(blob) - 100])  # the last record truncated
    return {"frames": n_frames}


def test_a_damaged_dive_replays_what_is_readable_and_reports_the_rest(
        small_dive: Path, tmp_path: Path) -> None:
    dive = tmp_path / "dive"
    shutil.copytree(small_dive, dive)
    done = _damage(dive)
    timed = len(read_camera_csv(dive / "camera.csv").rows)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "evls", "replay", str(dive), "--calib",
                        str(dive / "calib"), "--config", str(dive / "config.toml"), "--out",
                        str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    notes = summary["problems"]
    for name in ("camera.csv", "camera.avi", "serial.log", "sonar.bin"):
        assert any(n.startswith(f"{name}:") for n in notes), (name, notes)
        assert f"note: {name}:" in r.stdout
    assert any("video ends after" in n for n in notes)
    poses = read_poses_csv(out / "poses.csv")
    # What was readable was replayed: the frames the cut video still holds, minus frame 10.
    assert 0.6 * done["frames"] < len(poses) == summary["frames"] < timed
    assert sum(p.status == "ok" for p in poses) > 0.8 * len(poses)
    assert summary["serial_lines_ok"] > 100 and summary["sonar_packets_ok"] > 100
    # Frame 10 is missing, and its neighbours kept their own times.
    times = dict(read_camera_csv(small_dive / "camera.csv").rows)
    assert [p.t for p in poses[9:11]] == pytest.approx([times[9], times[11]], abs=1e-6)


def test_a_control_that_cannot_be_applied_is_noted_and_the_replay_goes_on(
        small_dive: Path, tmp_path: Path) -> None:
    dive = tmp_path / "dive"
    shutil.copytree(small_dive, dive)
    # A recorded calibration change whose markers file is gone, and a control nobody knows.
    (dive / "controls.log").write_text("50 1.0 markers 3.0\n60 1.1 warp_map 1.0\n")
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "evls", "replay", str(dive), "--calib",
                        str(dive / "calib"), "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    notes = json.loads((out / "summary.json").read_text())["problems"]
    assert any("markers 3 not applied" in n and "markers-3.toml" in n for n in notes), notes
    assert any("warp_map 1 not applied" in n and "unknown control" in n for n in notes), notes
    poses = read_poses_csv(out / "poses.csv")
    assert sum(p.status == "ok" for p in poses) > 0.8 * len(poses)  # the calibration held
