"""Lens calibration against OpenCV's own chessboard set and its published calibration.

The data (``tests/data/opencv_left/``, see its README) is OpenCV's ``samples/data/left*.jpg`` with
``left_intrinsics.yml``, the result of OpenCV's calibration sample on those 13 images (pinhole,
``flags = 2`` = CALIB_FIX_ASPECT_RATIO).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from evls.optics.calibrate import (
    REASON_DEGENERATE,
    REASON_ILL_CONDITIONED,
    REASON_NOT_FOUND,
    REASON_SIZE,
    REASON_UNREADABLE,
    CalibrationError,
    CalibrationResult,
    board_points,
    calibrate_from_points,
    calibrate_lens,
    find_board,
    parse_board,
)
from evls.optics.lens import Lens

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "opencv_left"
IMAGES = sorted(DATA.glob("left[0-9][0-9].jpg"))
BOARD = (9, 6)
SQUARE = 0.025


def _published() -> dict[str, float]:
    fs = cv2.FileStorage(str(DATA / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    try:
        K = fs.getNode("camera_matrix").mat()
        out = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
               "flags": fs.getNode("flags").real(),
               "nframes": fs.getNode("nframes").real()}
        err = fs.getNode("avg_reprojection_error")
        if not err.empty():
            out["rms"] = err.real()
        return out
    finally:
        fs.release()


@pytest.fixture(scope="module")
def pinhole() -> CalibrationResult:
    return calibrate_lens(IMAGES, BOARD, SQUARE, "pinhole", fix_aspect=True)


def test_data_is_the_opencv_sample_set() -> None:
    pub = _published()
    assert len(IMAGES) == 13 == pub["nframes"]
    assert int(pub["flags"]) == cv2.CALIB_FIX_ASPECT_RATIO


def test_pinhole_reproduces_published_intrinsics(pinhole: CalibrationResult) -> None:
    pub = _published()
    K = pinhole.lens.K
    ours = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    dev = {k: 100.0 * (ours[k] - pub[k]) / pub[k] for k in ours}
    print("deviation from left_intrinsics.yml, %: "
          + ", ".join(f"{k} {v:+.3f} ({ours[k]:.3f} vs {pub[k]:.3f})" for k, v in dev.items()))
    assert all(abs(v) < 0.5 for v in dev.values()), dev
    assert pinhole.lens.K[0, 0] == pinhole.lens.K[1, 1]  # fix-aspect held fx/fy at 1
    assert pinhole.lens.model == "pinhole" and pinhole.lens.image_size == (640, 480)
    assert len(pinhole.used) == 13 and not pinhole.rejected
    if "rms" in pub:
        print(f"RMS {pinhole.lens.rms_px:.4f} px vs published {pub['rms']:.4f} px "
              f"({pinhole.lens.rms_px - pub['rms']:+.4f} px)")
        assert abs(pinhole.lens.rms_px - pub["rms"]) < 0.1


def test_residuals_are_consistent_with_rms(pinhole: CalibrationResult) -> None:
    res = pinhole.residuals_px
    assert set(res) == set(IMAGES)
    n = BOARD[0] * BOARD[1]
    pooled = np.sqrt(sum(r * r * n for r in res.values()) / (n * len(res)))
    assert pooled == pytest.approx(pinhole.lens.rms_px, rel=1e-9)
    assert all(r.detector == "classic" for r in pinhole.images)


def test_fisheye_calibrates_the_same_set() -> None:
    result = calibrate_lens(IMAGES, BOARD, SQUARE, "fisheye")
    lens = result.lens
    print(f"fisheye RMS {lens.rms_px:.4f} px, fx {lens.K[0, 0]:.2f} fy {lens.K[1, 1]:.2f}")
    assert lens.model == "fisheye" and lens.D.shape == (4,)
    assert lens.rms_px < 0.6
    assert len(result.used) == 13
    assert result.flags & cv2.fisheye.CALIB_CHECK_COND


def test_bad_images_are_rejected_and_the_rest_calibrates(tmp_path: Path) -> None:
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(IMAGES[0])), (320, 240)))
    junk = tmp_path / "junk.jpg"
    junk.write_text("not a jpeg")
    images = [IMAGES[0], blank, junk, small, *IMAGES[1:6]]
    result = calibrate_lens(images, BOARD, SQUARE, "pinhole", fix_aspect=True)
    assert dict(result.rejected) == {blank: REASON_NOT_FOUND, junk: REASON_UNREADABLE,
                                     small: REASON_SIZE}
    assert result.used == [IMAGES[0], *IMAGES[1:6]]
    assert [r.path for r in result.images] == images
    assert result.lens.rms_px < 1.0


def test_too_few_usable_images_is_a_clear_error(tmp_path: Path) -> None:
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.zeros((480, 640), np.uint8))
    with pytest.raises(CalibrationError, match=r"only 2 of 3 images .* at least 3"):
        calibrate_lens([IMAGES[0], IMAGES[1], blank], BOARD, SQUARE, "pinhole")
    with pytest.raises(CalibrationError, match="pinhole model only"):
        calibrate_lens(IMAGES, BOARD, SQUARE, "fisheye", fix_aspect=True)


def _corners(n: int) -> list[np.ndarray]:
    out = []
    for p in IMAGES[:n]:
        c, _ = find_board(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), BOARD)
        assert c is not None
        out.append(c)
    return out


def test_fisheye_drops_a_view_opencv_flags_ill_conditioned(
        monkeypatch: pytest.MonkeyPatch) -> None:
    real = cv2.fisheye.calibrate
    calls: list[int] = []

    def fake(obj, img, *args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(len(obj))
        if len(calls) == 1:
            raise cv2.error("OpenCV(5.x) fisheye.cpp:1: error: (-3:Internal error) "
                            "CALIB_CHECK_COND - Ill-conditioned matrix for input array 2 "
                            "in function 'CalibrateExtrinsics'")
        return real(obj, img, *args, **kwargs)

    monkeypatch.setattr(cv2.fisheye, "calibrate", fake)
    pts = _corners(6)
    sol = calibrate_from_points([board_points(BOARD, SQUARE)] * 6, pts, (640, 480), "fisheye")
    assert calls == [6, 5]
    assert sol.dropped == {2: REASON_ILL_CONDITIONED}
    assert sorted(sol.residuals_px) == [0, 1, 3, 4, 5]


@pytest.mark.skipif(int(cv2.__version__.split(".")[0]) < 5,
                    reason="OpenCV 4 does not name the degenerate view")
def test_fisheye_drops_a_degenerate_view_and_reports_it(tmp_path: Path) -> None:
    pts = _corners(5)
    bad = np.full_like(pts[0], 200.0)  # every corner on one pixel: no pose can be found
    views = [*pts[:2], bad, *pts[2:]]
    sol = calibrate_from_points([board_points(BOARD, SQUARE)] * 6, views, (640, 480), "fisheye")
    assert sol.dropped == {2: REASON_DEGENERATE}
    assert sol.lens.rms_px < 0.6


def test_parse_board() -> None:
    assert parse_board("9x6") == (9, 6)
    assert parse_board("7X5") == (7, 5)
    for bad in ("9by6", "9x", "1x6", "9x6x2", ""):
        with pytest.raises(CalibrationError):
            parse_board(bad)


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "evls", "calibrate-lens", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


def test_cli_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "lens.toml"
    r = _cli(*map(str, IMAGES), "--board", "9x6", "--square", "0.025", "--model", "pinhole",
             "--fix-aspect", "--out", str(out))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert sum(" used " in ln for ln in lines) == 13
    assert any("RMS" in ln for ln in lines) and any(ln.startswith("K: fx") for ln in lines)
    lens = Lens.load(out)
    assert lens.model == "pinhole" and lens.image_size == (640, 480)
    assert abs(lens.K[0, 0] / _published()["fx"] - 1) < 0.005
    assert 0 < lens.rms_px < 1


def test_cli_usage_errors_are_one_line_exit_2(tmp_path: Path) -> None:
    common = ["--square", "0.025", "--out", str(tmp_path / "lens.toml")]
    cases = {
        "board": [str(IMAGES[0]), "--board", "9by6", *common],
        "no images": [str(tmp_path / "*.jpg"), "--board", "9x6", *common],
        "too few": [*map(str, IMAGES[:2]), "--board", "9x6", *common],
        "out folder": [*map(str, IMAGES[:3]), "--board", "9x6", "--square", "0.025",
                       "--out", str(tmp_path / "missing" / "lens.toml")],
    }
    for name, args in cases.items():
        r = _cli(*args)
        assert r.returncode == 2, (name, r.stdout, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, (name, r.stderr)
        assert r.stderr.startswith("evls calibrate-lens: error:"), (name, r.stderr)
    assert not (tmp_path / "lens.toml").exists()
