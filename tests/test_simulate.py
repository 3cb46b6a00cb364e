"""`evls simulate` end to end: the dive folder follows the contract and its video is honest."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import simulate_dive

from evls.calibration import load_calibration
from evls.config import load_config
from evls.divefiles import read_camera_csv, read_serial_log, read_sonar_bin
from evls.sim.serial_gen import depth_from_pressure
from evls.wire.imagenex import ReturnStreamParser
from evls.wire.nmea import DepthSentence, NmeaError, parse_line


def _simulate(out: Path, scenario: str, seed: int, duration: float = 3.0,
              size: str = "960x540") -> Path:
    return simulate_dive(out, scenario, seed, duration, size)


@pytest.fixture(scope="module")
def clean_dive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Full size: the 0.5 px criterion is for the camera as it ships (1920×1080 MJPEG).
    return _simulate(tmp_path_factory.mktemp("dives") / "clean", "clean", 11, size="1920x1080")


def test_folder_follows_the_contract(clean_dive: Path) -> None:
    d = clean_dive
    for name in ("dive.toml", "camera.avi", "camera.csv", "serial.log", "sonar.bin",
                 "config.toml", "calib/lens.toml", "calib/markers.toml", "truth/poses.csv",
                 "truth/scene.json", "truth/leds.csv", "truth/sonar_pings.csv"):
        assert (d / name).is_file(), name
    frames = read_camera_csv(d / "camera.csv")
    assert frames.bad == 0 and len(frames.rows) == 45
    times = [t for _, t in frames.rows]
    assert all(b > a for a, b in itertools.pairwise(times))
    cap = cv2.VideoCapture(str(d / "camera.avi"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == len(frames.rows)
    truth = (d / "truth" / "poses.csv").read_text().splitlines()
    assert truth[0] == "t,x,y,z,yaw,roll,pitch" and len(truth) == 46
    load_config(d / "config.toml")  # a dive's partial config is a valid config
    calib = load_calibration(d / "calib")
    assert len(calib.markers) == 8 and calib.lens.image_size == (1920, 1080)
    scene = json.loads((d / "truth" / "scene.json").read_text())
    assert {x["kind"] for x in scene["debris"]} == {"box", "pipe", "dome"}


def test_video_led_centroids_land_on_the_projected_strip_centres(clean_dive: Path) -> None:
    leds = np.genfromtxt(clean_dive / "truth" / "leds.csv", delimiter=",", names=True)
    cap = cv2.VideoCapture(str(clean_dive / "camera.avi"))
    errors = []
    for row in leds:
        ok, img = cap.read()
        assert ok
        f = img.astype(np.float64)
        b, g, r = f[..., 0], f[..., 1], f[..., 2]
        for (u, v), score in (((row["red_u"], row["red_v"]), r - np.maximum(g, b)),
                              ((row["green_u"], row["green_v"]), g - np.maximum(r, b))):
            x0, y0 = round(u) - 12, round(v) - 12
            win = score[y0 : y0 + 25, x0 : x0 + 25]
            w = np.clip(win - np.percentile(win, 50) - 10, 0, None)
            assert w.sum() > 0, "LED not visible"
            ys, xs = np.mgrid[y0 : y0 + 25, x0 : x0 + 25]
            cu, cv = (w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()
            errors.append(np.hypot(cu - u, cv - v))
    assert max(errors) < 0.5, f"max centroid error {max(errors):.3f} px"


def test_serial_log_pressure_gives_the_true_depth(clean_dive: Path) -> None:
    hidden = json.loads((clean_dive / "truth" / "serial.json").read_text())
    truth = np.genfromtxt(clean_dive / "truth" / "poses.csv", delimiter=",", names=True)
    log = read_serial_log(clean_dive / "serial.log")
    assert log.bad == 0
    errs = []
    for t, raw in log.rows:
        try:
            s = parse_line(raw)
        except NmeaError:
            continue
        if isinstance(s, DepthSentence) and truth["t"][0] <= t - 0.006 <= truth["t"][-1]:
            depth = depth_from_pressure(s.p_mbar, hidden["surface_mbar"], hidden["density_kg_m3"])
            true_depth = -np.interp(t - 0.006, truth["t"], truth["z"])
            errs.append(depth - true_depth)
    assert len(errs) > 40
    assert abs(np.mean(errs)) < 0.002 and np.std(errs) < 0.005


def test_sonar_stream_parses_to_one_return_per_ping(clean_dive: Path) -> None:
    records = read_sonar_bin(clean_dive / "sonar.bin")
    pings = (clean_dive / "truth" / "sonar_pings.csv").read_text().splitlines()[1:]
    parser = ReturnStreamParser()
    got = [ret for t, chunk in records.rows for _, ret in parser.feed(t, chunk)]
    assert parser.bad_packets == 0  # the clean scenario has no sonar faults
    assert len(got) == len(pings)
    steps = np.diff([r.head_angle_deg for r in got])
    assert np.all(np.isclose((steps + 180) % 360 - 180, 0.9, atol=1e-6))


def test_same_seed_same_dive_other_seed_other_dive(tmp_path: Path) -> None:
    a = _simulate(tmp_path / "a", "naraha", 4, duration=1.0, size="640x360")
    b = _simulate(tmp_path / "b", "naraha", 4, duration=1.0, size="640x360")
    c = _simulate(tmp_path / "c", "naraha", 5, duration=1.0, size="640x360")
    for f in sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file()):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (a / "truth" / "poses.csv").read_bytes() != (c / "truth" / "poses.csv").read_bytes()
    assert (a / "camera.avi").read_bytes() != (c / "camera.avi").read_bytes()


def test_bad_arguments_exit_2_with_one_line(tmp_path: Path) -> None:
    for args in (["--size", "big"], ["--scenario", "moon"], ["--fps", "-3"]):
        r = subprocess.run([sys.executable, "-m", "evls", "simulate", "--out",
                            str(tmp_path / "x"), *args], capture_output=True, text=True)
        assert r.returncode == 2
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
