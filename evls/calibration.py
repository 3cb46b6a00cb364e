"""The calibration folder (``lens.toml`` + ``markers.toml``) and turning it into a camera.

At start the operator's marker pixels are refined to sub-pixel disc centres on the first frame
(with the disc-centroid bias corrected) and the camera pose is fitted to all eight markers through
the refracting surface (:mod:`evls.optics.camera_fit`). The fit's per-marker residuals go into
``summary.json``.

A new tank starts *uncalibrated*: ``markers.toml`` may lack pixels (or be missing: then the
default Naraha layout is assumed). The live daemon starts all the same and the operator clicks
the markers on the calibration page (:mod:`evls.webapp`); a headless replay refuses.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from evls.optics.lens import Lens, LensError
from evls.optics.markers import MarkerFileError, MarkerSpec, default_markers, load_markers


class CalibrationError(ValueError):
    """A calibration folder that cannot be used (one line naming the file and problem)."""


@dataclass(frozen=True)
class Calibration:
    """Intrinsics plus the eight markers (world positions and clicked pixels)."""

    lens: Lens
    markers: list[MarkerSpec]
    source: Path

    @property
    def marker_depth_m(self) -> float:
        """D: how far the lower square hangs below the surface square, m."""
        zs = [m.world[2] for m in self.markers]
        return max(zs) - min(zs)

    @property
    def complete(self) -> bool:
        """Every marker has a pixel: the camera can be fitted."""
        return all(m.pixel is not None for m in self.markers)

    @property
    def markers_path(self) -> Path:
        """The ``markers.toml`` this calibration reads and the calibration page writes."""
        return self.source / "markers.toml"


def load_calibration(folder: Path, *, require_pixels: bool = True) -> Calibration:
    """Read ``folder/lens.toml`` and ``folder/markers.toml``.

    Args:
        folder: the calibration folder.
        require_pixels: every marker needs a pixel (a replay). If False (the live daemon, whose
            operator can click them on the calibration page), markers may lack pixels and a
            missing ``markers.toml`` means the default layout (2 m square, D = 1 m).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: calibration folder not found")
    try:
        lens = Lens.load(folder / "lens.toml")
        if not require_pixels and not (folder / "markers.toml").exists():
            markers = default_markers()
        else:
            markers = load_markers(folder / "markers.toml")
    except (LensError, MarkerFileError) as exc:
        raise CalibrationError(str(exc)) from None
    missing = [m.name for m in markers if m.pixel is None]
    if missing and require_pixels:
        raise CalibrationError(
            f"{folder / 'markers.toml'}: no pixel for {', '.join(missing)} (click the markers "
            "on the calibration page first)")
    if len(markers) < 6:
        raise CalibrationError(f"{folder / 'markers.toml'}: {len(markers)} markers; the fit "
                               "needs the eight of the marker cube")
    return Calibration(lens, markers, folder)
