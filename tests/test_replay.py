"""`evls replay` and `evls evaluate` end to end on simulated dives."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import simulate_dive

from evls.outputs import read_poses_csv

pytestmark = pytest.mark.timeout(300)


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "evls", *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def occluded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate_dive(tmp_path_factory.mktemp("dives") / "occ", "occluded", 12, 14, "960x540")


def _replay(dive: Path, out: Path, *extra: str) -> None:
    r = _run("replay", str(dive), "--calib", str(dive / "calib"), "--config",
             str(dive / "config.toml"), "--out", str(out), *extra)
    assert r.returncode == 0, r.stderr
    assert "frames" in r.stdout


def test_replay_twice_gives_identical_output(occluded: Path, tmp_path: Path) -> None:
    _replay(occluded, tmp_path / "a")
    _replay(occluded, tmp_path / "b")
    for name in ("poses.csv", "cloud.ply", "debris.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    a = json.loads((tmp_path / "a" / "summary.json").read_text())
    b = json.loads((tmp_path / "b" / "summary.json").read_text())
    a.pop("timings"), b.pop("timings")
    assert a == b


def test_replay_without_config_uses_the_dives_own(occluded: Path, tmp_path: Path) -> None:
    _replay(occluded, tmp_path / "given")
    r = _run("replay", str(occluded), "--calib", str(occluded / "calib"), "--out",
             str(tmp_path / "own"))
    assert r.returncode == 0, r.stderr
    assert f"config: {occluded / 'config.toml'}" in r.stdout
    assert (tmp_path / "own" / "poses.csv").read_bytes() == \
        (tmp_path / "given" / "poses.csv").read_bytes()
    s = json.loads((tmp_path / "own" / "summary.json").read_text())
    assert s["fusion"]["surface_from"] == "config"  # the dive's [water] surface_mbar


def test_a_lost_led_gives_predicted_not_a_wrong_yaw(occluded: Path, tmp_path: Path) -> None:
    _replay(occluded, tmp_path / "out")
    poses = read_poses_csv(tmp_path / "out" / "poses.csv")
    leds = np.genfromtxt(occluded / "truth" / "leds.csv", delimiter=",", names=True)
    truth = np.genfromtxt(occluded / "truth" / "poses.csv", delimiter=",", names=True)
    one_hidden = (leds["red_visible"] + leds["green_visible"]) == 1
    assert one_hidden.sum() > 5, "the dive must hide one LED for a while"
    checked = 0
    for k in np.flatnonzero(one_hidden):
        p = poses[k]
        assert p.status != "ok", f"frame {k}: one LED hidden, but status ok"
        if p.status == "predicted":
            yaw_err = abs((p.yaw - truth["yaw"][k] + math.pi) % (2 * math.pi) - math.pi)
            assert math.degrees(yaw_err) < 2.0, f"frame {k}: yaw off by {math.degrees(yaw_err)}°"
            pos_err = math.dist((p.x, p.y, p.z), (truth["x"][k], truth["y"][k], truth["z"][k]))
            assert pos_err < 0.05, f"frame {k}: position off by {pos_err * 1000:.0f} mm"
            checked += 1
    assert checked > 5


def test_evaluate_scores_both_methods(occluded: Path, tmp_path: Path) -> None:
    cube_cfg = tmp_path / "cube.toml"
    cube_cfg.write_text((occluded / "config.toml").read_text() + '\n[pose]\nmethod = "cube"\n')
    _replay(occluded, tmp_path / "refr")
    r = _run("replay", str(occluded), "--calib", str(occluded / "calib"), "--config",
             str(cube_cfg), "--out", str(tmp_path / "cube"))
    assert r.returncode == 0, r.stderr
    scores = {}
    for name in ("refr", "cube"):
        r = _run("evaluate", str(tmp_path / name), "--dive", str(occluded))
        assert r.returncode == 0, r.stderr
        assert "position error" in r.stdout
        scores[name] = json.loads((tmp_path / name / "eval.json").read_text())
        assert (tmp_path / name / "eval.png").stat().st_size > 1000
    refr, cube = scores["refr"]["poses"], scores["cube"]["poses"]
    assert scores["cube"]["method"] == "cube" and scores["refr"]["method"] == "refractive"
    assert refr["position_3d_mm"]["mean"] < 5.0
    # The paper's method is fine inside its cube and wrong below it.
    assert cube["below_cube_mm"]["mean"] > 5 * refr["below_cube_mm"]["mean"]


def test_bad_inputs_exit_2_with_one_line(tmp_path: Path, occluded: Path) -> None:
    cases = [
        ("replay", str(tmp_path / "nodive"), "--calib", str(occluded / "calib"), "--out",
         str(tmp_path / "o")),
        ("replay", str(occluded), "--calib", str(tmp_path / "nocalib"), "--out",
         str(tmp_path / "o")),
        ("evaluate", str(tmp_path / "nothing"), "--dive", str(occluded)),
    ]
    for args in cases:
        r = _run(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
