"""An uncalibrated start and a calibration swapped in between two frames
(Pipeline.set_markers); the calibration folder's files (defaults, atomic save with a backup);
the auto-suggested discs."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from conftest import truth_markers, uncalibrated

from evls.calibration import CalibrationError, load_calibration
from evls.config import load_config
from evls.optics.disc import find_disc_candidates
from evls.optics.markers import (
    MARKER_NAMES,
    MarkerSpec,
    default_markers,
    load_markers,
    save_markers_atomic,
)
from evls.pipeline import Pipeline
from evls.samples import Frame
from evls.sources.dive import DiveReader

pytestmark = pytest.mark.timeout(180)


def test_uncalibrated_folder_loads_for_the_daemon_not_for_a_replay(calib_dive: Path,
                                                                   tmp_path: Path) -> None:
    calib = uncalibrated(calib_dive, tmp_path / "c")
    with pytest.raises(CalibrationError, match="no pixel for P1, P2"):
        load_calibration(calib)
    c = load_calibration(calib, require_pixels=False)
    assert not c.complete and c.markers_path == calib / "markers.toml"
    (calib / "markers.toml").unlink()  # a new tank: the default layout
    c = load_calibration(calib, require_pixels=False)
    assert [m.world for m in c.markers] == [m.world for m in default_markers()]
    with pytest.raises(CalibrationError, match="markers file not found"):
        load_calibration(calib)


def test_default_markers_are_the_naraha_layout() -> None:
    m = default_markers()
    assert tuple(x.name for x in m) == MARKER_NAMES
    assert m[0].world == (-1.0, -1.0, 0.0) and m[2].world == (1.0, 1.0, 0.0)
    assert m[6].world == (1.0, 1.0, -1.0) and all(x.pixel is None for x in m)
    assert default_markers(3.0, 0.5)[5].world == (1.5, -1.5, -0.5)


def test_atomic_save_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "markers.toml"
    assert save_markers_atomic(path, default_markers()) is None
    first = path.read_text()
    new = [MarkerSpec(m.name, m.world, (100.0 + k, 50.0)) for k, m in
           enumerate(default_markers())]
    backup = save_markers_atomic(path, new, "a header")
    assert backup == tmp_path / "markers.toml.bak" and backup.read_text() == first
    assert [m.pixel for m in load_markers(path)] == [m.pixel for m in new]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["markers.toml", "markers.toml.bak"]


def test_disc_candidates_find_the_eight_markers(calib_dive: Path) -> None:
    frame = next(DiveReader(calib_dive).frames())
    cands = find_disc_candidates(frame.image)
    c = np.array([x.center_px for x in cands])
    for m in truth_markers(calib_dive):
        assert np.min(np.hypot(*(c - m.pixel).T)) < 3.0, m.name


def test_set_markers_between_two_frames(calib_dive: Path, tmp_path: Path) -> None:
    """Uncalibrated: frames come out lost and the serial line is kept only for the last
    seconds; with the markers set, the next frames are fixes, at the true positions."""
    calib = load_calibration(uncalibrated(calib_dive, tmp_path / "c"), require_pixels=False)
    cfg = load_config(calib_dive / "config.toml")
    p = Pipeline(cfg, calib)
    poses = []
    frames = 0
    samples = DiveReader(calib_dive).samples()
    for s in samples:
        poses += p.feed(s)
        frames += isinstance(s, Frame)
        if frames == 40:
            break
    assert p.fusion is None and p.calibration_version == 0
    assert poses and {x.status for x in poses} == {"lost"}
    kept = [line.t for line in p._pre_fusion]
    assert kept[-1] - kept[0] <= p.uncalibrated_keep_s

    fit = p.set_markers(truth_markers(calib_dive))
    assert fit.rms_px < 0.01 and p.calibration_version == 1
    n_before = len(poses)
    for s in samples:
        poses += p.feed(s)
    poses += p.finish()
    after = poses[n_before:]
    with open(calib_dive / "truth" / "poses.csv") as f:
        truth = {round(float(r["t"]), 6): r for r in csv.DictReader(f)}
    errs = [np.linalg.norm([getattr(x, a) - float(truth[round(x.t, 6)][a]) for a in "xyz"])
            for x in after[5:] if x.status == "ok"]
    assert len(errs) > 0.8 * len(after[5:])
    assert float(np.median(errs)) < 0.005, np.median(errs)
