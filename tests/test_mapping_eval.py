"""Point–surface distances (evls.mapping.scene_distance) against hand-computed cases, and the
cloud evaluation (evls.evaluate_cloud) on a hand-made dive folder."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from evls.evaluate_cloud import CloudEvaluationError, debris_truth, evaluate_cloud
from evls.mapping.ply import write_ply
from evls.mapping.scene_distance import (
    box_distance,
    disc_distance,
    dome_distance,
    pipe_distance,
    scene_distance,
    wall_distance,
)
from evls.sim.scene import SCENARIOS, Box, Dome, Pipe, Scene, Tank

ZF = -5.0


def test_wall() -> None:
    d = wall_distance([[1.0, 0.0, -2.0], [0.0, 3.0, -2.0], [2.5, 0.0, 1.0], [0.0, -2.0, -6.0],
                       [1.5, 2.0, -3.0]], 2.5, ZF, 0.0)
    np.testing.assert_allclose(d, [1.5, 0.5, 1.0, math.hypot(0.5, 1.0), 0.0], atol=1e-12)


def test_floor_and_surface_discs() -> None:
    d = disc_distance([[0.0, 0.0, -4.0], [3.0, 0.0, -5.0], [3.0, 0.0, -4.0], [1.0, 1.0, -5.0]],
                      2.5, ZF)
    np.testing.assert_allclose(d, [1.0, 0.5, math.hypot(0.5, 1.0), 0.0], atol=1e-12)
    np.testing.assert_allclose(disc_distance([[0.3, 0.4, -0.25]], 2.5, 0.0), [0.25])


def test_box() -> None:
    b = Box("box", "b", (1.0, 1.0), (0.6, 0.4, 0.3), math.radians(30.0))
    c, s = math.cos(b.yaw_rad), math.sin(b.yaw_rad)

    def at(u: float, v: float, h: float) -> list[float]:  # box frame → map
        return [1.0 + c * u - s * v, 1.0 + s * u + c * v, ZF + h]

    d = box_distance([at(0, 0, 0.5), at(0, 0, 0.15), at(0.4, 0, 0.15), at(0.4, 0.3, 0.4),
                      at(0.3, 0.1, 0.2), at(0.25, 0.0, 0.15)], b, ZF)
    np.testing.assert_allclose(
        d, [0.2, 0.15, 0.1, math.sqrt(0.1**2 + 0.1**2 + 0.1**2), 0.0, 0.05], atol=1e-12)


def test_pipe() -> None:
    p = Pipe("pipe", "p", (0.0, 0.0), (1.0, 0.0), 0.1)
    d = pipe_distance([[0.5, 0.0, ZF + 0.3], [1.2, 0.0, ZF + 0.1], [1.1, 0.2, ZF + 0.1],
                       [0.5, 0.0, ZF + 0.1], [0.5, 0.0, ZF + 0.15], [0.02, 0.0, ZF + 0.1],
                       [0.5, 0.1, ZF + 0.1]], p, ZF)
    np.testing.assert_allclose(d, [0.1, 0.2, math.hypot(0.1, 0.1), 0.1, 0.05, 0.02, 0.0],
                               atol=1e-12)


def test_dome() -> None:
    dome = Dome("dome", "d", (0.5, -0.5), 0.4, 0.2)
    assert dome.sphere_radius_m == pytest.approx(0.5)  # (0.16 + 0.04) / 0.4
    w = math.hypot(0.6, 0.5)  # from the sphere centre (0.3 below the floor)
    d = dome_distance([[0.5, -0.5, ZF + 0.5], [1.5, -0.5, ZF], [1.1, -0.5, ZF + 0.2],
                       [0.5, -0.5, ZF + 0.1], [0.9, -0.5, ZF], [0.5, -0.1, ZF + 0.3]], dome, ZF)
    # Apex 0.3 above; on the floor 0.6 beyond the rim; off the flank (projection above the
    # floor); inside, 0.1 under the apex (and 0.1 above the base); on the rim; beyond the
    # rim's edge at a height where the rim circle is nearest.
    np.testing.assert_allclose(d[:5], [0.3, 0.6, w - 0.5, 0.1, 0.0], atol=1e-12)
    # Radial projection of (0, 0.4, 0.6) from the centre: z = −0.3 + 0.5 · 0.6/|·| > floor.
    assert d[5] == pytest.approx(math.hypot(0.4, 0.6) - 0.5, abs=1e-12)


def test_scene_distance_picks_the_nearest_surface() -> None:
    box = Box("box", "crate", (1.0, 0.0), (0.4, 0.4, 0.4), 0.0)
    d, which = scene_distance([[0.0, 0.0, -4.9], [2.45, 0.0, -2.0], [0.0, 0.0, -0.02],
                               [1.0, 0.0, -4.55]], Tank(), [box])
    np.testing.assert_allclose(d, [0.1, 0.05, 0.02, 0.05], atol=1e-12)
    assert which.tolist() == ["floor", "wall", "surface", "crate"]


def test_debris_truth_dimensions() -> None:
    t = debris_truth(Box("box", "b", (0.0, 0.0), (0.3, 0.5, 0.2), 0.0))
    assert (t["length_m"], t["width_m"], t["orientation_deg"]) == (0.5, 0.3, 90.0)
    p = debris_truth(Pipe("pipe", "p", (0.0, 0.0), (0.0, 0.8), 0.1))
    assert p["length_m"] == pytest.approx(0.8) and p["height_m"] == pytest.approx(0.2)
    assert p["orientation_deg"] == pytest.approx(90.0)
    d = debris_truth(Dome("dome", "d", (0.0, 0.0), 0.4, 0.2))
    assert d["volume_m3"] == pytest.approx(math.pi * 0.2 * (3 * 0.16 + 0.04) / 6)


def make_dive(root: Path) -> Path:
    """A dive folder with a scene, two debris hits and one floor hit in sonar_pings.csv."""
    box = Box("box", "crate", (1.0, 0.0), (0.4, 0.4, 0.4), 0.0)
    pipe = Pipe("pipe", "pipe", (-1.0, -0.5), (-1.0, 0.5), 0.1)
    scene = Scene("test", 0, Tank(), [], [box, pipe], SCENARIOS["clean"].camera)
    (root / "truth").mkdir(parents=True)
    (root / "truth" / "scene.json").write_text(json.dumps(scene.to_json()))
    (root / "truth" / "sonar_pings.csv").write_text(
        "t,head_deg,sonar_x,sonar_y,sonar_z,hit_x,hit_y,hit_z,object\n"
        "0.1,0.0,1.0,0.0,-2.0,1.0,0.0,-4.6,crate\n"
        "0.2,0.0,-1.0,0.0,-2.0,-1.0,0.0,-4.8,pipe\n"
        "0.3,0.0,0.0,0.0,-2.0,0.0,0.0,-5.0,floor\n"
        "0.4,90.0,0.0,0.0,-2.0,,,,\n")
    return root


def test_evaluate_cloud_on_a_hand_made_dive(tmp_path: Path) -> None:
    dive = make_dive(tmp_path / "dive")
    out = tmp_path / "out"
    out.mkdir()
    # Points 10 mm above the crate's top, 30 mm off the floor and 80 mm from the pipe's crest.
    cloud = [[1.0, 0.03, -4.59], [0.0, 1.0, -4.97], [-1.0, 0.0, -4.72]]
    write_ply(out / "cloud.ply", cloud, [0.5, 0.5, 0.5])
    (out / "debris.json").write_text(json.dumps({"floor_z_m": -5.0, "objects": [
        {"id": 1, "shape": "flat", "centroid_xy": [1.02, 0.0], "length_m": 0.42,
         "width_m": 0.38, "orientation_deg": 2.0, "height_m": 0.41, "volume_m3": 0.064},
        {"id": 2, "shape": "flat", "centroid_xy": [0.0, 2.0], "length_m": 0.1,
         "width_m": 0.1, "orientation_deg": 0.0, "height_m": 0.1, "volume_m3": 0.001}]}))
    r = evaluate_cloud(out / "cloud.ply", dive)
    assert r["points"] == 3
    assert r["distance_mm"]["median"] == pytest.approx(30.0, abs=1e-3)
    assert r["by_surface"]["crate"]["median"] == pytest.approx(10.0, abs=1e-3)
    assert r["by_surface"]["pipe"]["median"] == pytest.approx(80.0, abs=1e-3)
    cov = r["coverage"]
    # Two debris hits reached; the crate's has a point 32 mm away, the pipe's none within 50 mm.
    assert cov["debris_hits"] == 2 and cov["covered"] == 1 and cov["share"] == 0.5
    assert cov["by_object"]["crate"]["share"] == 1.0
    deb = r["debris"]
    assert deb["found"] == 1 and not deb["all_found"] and deb["false_positives"] == 1
    crate = next(o for o in deb["objects"] if o["name"] == "crate")
    assert crate["length_error_mm"] == pytest.approx(20.0)
    assert crate["width_error_mm"] == pytest.approx(-20.0)
    assert crate["height_error_mm"] == pytest.approx(10.0)
    assert crate["orientation_error_deg"] == pytest.approx(2.0)
    assert crate["within_50mm"]
    pipe = next(o for o in deb["objects"] if o["name"] == "pipe")
    assert not pipe["found"] and pipe["beam_hits"] == 1
    assert deb["reached"] == 2 and not deb["all_reached_found"]


def test_evaluate_cloud_errors(tmp_path: Path) -> None:
    with pytest.raises(CloudEvaluationError, match="not found"):
        evaluate_cloud(tmp_path / "none.ply", tmp_path)
    write_ply(tmp_path / "c.ply", [[0.0, 0.0, -1.0]], [1.0])
    with pytest.raises(CloudEvaluationError, match=r"scene\.json"):
        evaluate_cloud(tmp_path / "c.ply", tmp_path)
