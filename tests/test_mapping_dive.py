"""The sonar mapper end to end on a simulated dive, placed with the true poses: accuracy and
coverage targets, the outputs, and beam-time against latest-pose placement."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evls.evaluate_cloud import evaluate_cloud, format_cloud_report
from evls.mapping.mapper import MapSettings, SonarMapper
from evls.mapping.ply import read_ply
from evls.mapping.truth import TruthPoses, make_sonar_dive, map_dive


@pytest.fixture(scope="module")
def dive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_sonar_dive(tmp_path_factory.mktemp("dive") / "d", seed=13, duration_s=60.0)


@pytest.fixture(scope="module")
def scored(dive: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    out = {}
    for placement in ("beam_time", "latest"):
        folder = tmp_path_factory.mktemp(placement)
        mapper = map_dive(dive, MapSettings(placement=placement))  # type: ignore[arg-type]
        mapper.write_outputs(folder)
        out[placement] = {"eval": evaluate_cloud(folder / "cloud.ply", dive), "dir": folder,
                          "mapper": mapper}
    return out


def test_accuracy_and_coverage_targets(scored: dict[str, dict]) -> None:
    r = scored["beam_time"]["eval"]
    print(format_cloud_report(r))
    assert r["points"] > 2000
    assert r["distance_mm"]["median"] <= 20.0
    assert r["distance_mm"]["p90"] <= 50.0
    assert r["coverage"]["debris_hits"] > 50
    assert r["coverage"]["share"] >= 0.9
    # Debris points are as good as the rest.
    for name in ("box", "pile"):
        assert r["by_surface"][name]["median"] <= 20.0


def test_latest_pose_placement_is_measurably_worse(scored: dict[str, dict]) -> None:
    good = scored["beam_time"]["eval"]["distance_mm"]
    bad = scored["latest"]["eval"]["distance_mm"]
    print("beam time", good, "\nlatest   ", bad)
    assert bad["median"] > 1.5 * good["median"]
    assert bad["p90"] > 2.0 * good["p90"]


def test_outputs_and_counters(scored: dict[str, dict], dive: Path) -> None:
    folder: Path = scored["beam_time"]["dir"]
    mapper: SonarMapper = scored["beam_time"]["mapper"]
    cloud = read_ply(folder / "cloud.ply")
    assert len(cloud.xyz) == len(mapper.cloud())
    assert cloud.intensity is not None and np.all((cloud.intensity > 0) & (cloud.intensity <= 1))
    assert cloud.hits is not None and cloud.hits.min() >= 1
    # Everything in the tank: nothing above the surface mask, nothing below the floor's margin.
    assert cloud.xyz[:, 2].max() <= -0.05 and cloud.xyz[:, 2].min() >= -5.05
    assert (folder / "debris.json").exists() and (folder / "debris.png").exists()
    s = mapper.summary()
    pings = len((dive / "truth" / "sonar_pings.csv").read_text().splitlines()) - 1
    # Every good packet became a beam; the faults the simulator injects are counted as bad.
    assert s["beams"] == s["sonar_packets_ok"] > pings - 10
    assert s["sonar_packets_bad"] >= 1
    # The sonar starts ~0.45 s before the first camera frame: those beams have no pose yet and
    # are set aside (kept), the rest are placed.
    assert s["beams_placed"] + s["beams_lost"] == s["beams"]
    assert 30 < s["beams_lost"] < 60 and s["beams_set_aside_now"] == s["beams_lost"]
    assert s["points_mapped"] + s["points_masked"] == s["points_detected"]
    assert s["map"]["voxels"] >= len(cloud.xyz)


def test_pipeline_style_driving_equals_one_shot(dive: Path) -> None:
    """Placing beam by beam as frames are fused gives the same map as placing all at the end."""
    poses = TruthPoses.load(dive)
    incremental = map_dive(dive, MapSettings(), poses=poses).cloud()
    from evls.divefiles import read_sonar_bin
    from evls.mapping.truth import dive_mount

    m = SonarMapper(MapSettings(), dive_mount(dive))
    for t, data in read_sonar_bin(dive / "sonar.bin").rows:
        m.feed(t, data)
        while m.queued > 3000:  # the queue is bounded; keep it below its cap
            m.place(poses.pose_at, until=t - 1.0)
    m.place(poses.pose_at)
    once = m.cloud()
    assert len(once) == len(incremental)
    np.testing.assert_allclose(once.xyz, incremental.xyz, atol=1e-6)
