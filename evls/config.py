"""The configuration file: one TOML file, mapped one-to-one onto these pydantic models.

Every key has a default, so a file may give any subset of sections and keys; unknown keys and
bad values are errors (:class:`ConfigError`, one line naming the key). ``config.example.toml``
at the top of the repository documents every key with its unit; a test keeps the two in step.

Each source (camera, serial, sonar) is either ``live`` — a device: a camera index or URL, a
pyserial URL or device path, a ``host:port`` — or ``file``: the matching file of a recorded dive
folder, played at its recorded pace. ``evls replay`` ignores the sources and reads the dive.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

SONAR_RANGES_M = (0.125, 0.25, 0.5, 0.75, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
SONAR_STEPS_DEG = (0.0, 0.3, 0.6, 0.9, 1.2, 2.4)

Vec3 = tuple[float, float, float]


class ConfigError(ValueError):
    """A configuration problem, with a one-line message naming the file and key."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


SourceKind = Literal["live", "file"]


class CameraConfig(_Section):
    """``[camera]``: where frames come from."""

    source: SourceKind = "live"
    device: str = "0"
    file: str = ""
    fps: Annotated[float, Field(gt=0, le=240)] = 15.0
    width: Annotated[int, Field(ge=0)] = 0
    height: Annotated[int, Field(ge=0)] = 0
    loop: bool = False


class SerialConfig(_Section):
    """``[serial]``: the vehicle's depth + IMU line (INTERFACES.md §5)."""

    source: SourceKind = "live"
    device: str = "/dev/ttyUSB0"
    file: str = ""
    baudrate: Annotated[int, Field(gt=0)] = 115200


class SonarConfig(_Section):
    """``[sonar]``: the IMAGENEX 831L head (INTERFACES.md §6) and where it sits on the vehicle."""

    source: SourceKind = "live"
    device: str = "127.0.0.1:4040"
    file: str = ""
    range_m: float = 5.0
    start_gain_db: Annotated[int, Field(ge=0, le=40)] = 20
    absorption_db_m: Annotated[float, Field(ge=0, le=2.55)] = 0.17
    train_angle_deg: Annotated[float, Field(ge=-360, le=360)] = 0.0
    sector_deg: Annotated[float, Field(ge=0, le=360)] = 360.0
    step_deg: float = 0.9
    pulse_us: Annotated[float, Field(ge=10, le=2550)] = 100.0
    profile_min_range_m: Annotated[float, Field(ge=0, le=2.5)] = 0.1
    frequency_khz: Annotated[float, Field(ge=2150, le=2350)] = 2250.0
    profile: bool = False
    mount_xyz: Vec3 = (0.15, 0.0, 0.0)
    mount_rpy_deg: Vec3 = (0.0, 0.0, 0.0)
    status_layout: Literal["q", "j"] = "q"
    profile_unit_m: Annotated[float, Field(gt=0)] = 0.0005
    train_angle_offset_deg: float = 0.0
    pulse_unit_us: Literal[1.0, 10.0] = 10.0
    timeout_s: Annotated[float, Field(gt=0)] = 1.0
    reconnect_max_s: Annotated[float, Field(gt=0)] = 5.0

    @field_validator("range_m")
    @classmethod
    def _range(cls, v: float) -> float:
        if v not in SONAR_RANGES_M:
            raise ValueError(f"must be one of {', '.join(f'{r:g}' for r in SONAR_RANGES_M)} m")
        return v

    @field_validator("step_deg")
    @classmethod
    def _step(cls, v: float) -> float:
        if not any(abs(v - s) < 1e-9 for s in SONAR_STEPS_DEG):
            raise ValueError(f"must be one of {', '.join(f'{s:g}' for s in SONAR_STEPS_DEG)} deg")
        return v

    @field_validator("frequency_khz")
    @classmethod
    def _freq(cls, v: float) -> float:
        if abs((v - 2150.0) / 5.0 - round((v - 2150.0) / 5.0)) > 1e-9:
            raise ValueError("must be a multiple of 5 kHz")
        return v

    @field_validator("train_angle_deg", "sector_deg")
    @classmethod
    def _three(cls, v: float) -> float:
        if abs(v / 3.0 - round(v / 3.0)) > 1e-9:
            raise ValueError("must be a multiple of 3 deg")
        return v


class VehicleConfig(_Section):
    """``[vehicle]``: where things are on the vehicle, ``base_link``, m (INTERFACES.md §2)."""

    led_red: Vec3 = (0.10, 0.0, 0.08)
    led_green: Vec3 = (-0.10, 0.0, 0.08)
    depth_sensor: Vec3 = (0.0, 0.0, 0.0)


class WaterConfig(_Section):
    """``[water]``: the medium."""

    density_kg_m3: Annotated[float, Field(ge=900, le=1100)] = 997.0
    surface_mbar: Annotated[float, Field(ge=0, le=2000)] = 0.0
    refractive_index: Annotated[float, Field(ge=1.3, le=1.4)] = 1.333


class PoseConfig(_Section):
    """``[pose]``: how LED pixels become a position."""

    method: Literal["refractive", "cube"] = "refractive"
    predict_s: Annotated[float, Field(gt=0, le=10)] = 0.6


class TankConfig(_Section):
    """``[tank]``: the tank's shape in ``map`` (bounds the map; drawn in the viewer)."""

    radius_m: Annotated[float, Field(gt=0, le=50)] = 2.5
    depth_m: Annotated[float, Field(gt=0, le=50)] = 5.0
    center_xy: tuple[float, float] = (0.0, 0.0)


class MapConfig(_Section):
    """``[map]``: sonar beams into the voxel map."""

    voxel_m: Annotated[float, Field(ge=0.002, le=0.5)] = 0.02
    placement: Literal["beam_time", "latest"] = "beam_time"
    threshold: Annotated[float, Field(ge=0, le=255)] = 60.0
    threshold_rel: Annotated[float, Field(ge=0, le=1)] = 0.0
    min_range_m: Annotated[float, Field(ge=0, le=6)] = 0.15
    max_range_m: Annotated[float, Field(ge=0, le=6)] = 0.0
    returns: Literal["first", "all"] = "first"
    surface_mask_m: float = 0.05
    place_predicted: bool = True
    max_voxels: Annotated[int, Field(ge=1000, le=100_000_000)] = 4_000_000
    speckle_keep_hits: Annotated[int, Field(ge=1)] = 3
    speckle_min_neighbours: Annotated[int, Field(ge=0)] = 1
    speckle_radius_m: Annotated[float, Field(gt=0, le=1)] = 0.1


class DebrisConfig(_Section):
    """``[debris]``: finding objects on the floor in the map."""

    cell_m: Annotated[float, Field(ge=0.005, le=0.5)] = 0.02
    min_height_m: Annotated[float, Field(gt=0, le=2)] = 0.04
    max_height_m: Annotated[float, Field(gt=0, le=10)] = 1.5
    wall_margin_m: Annotated[float, Field(ge=0, le=2)] = 0.15
    join_m: Annotated[float, Field(ge=0, le=2)] = 0.3
    min_points: Annotated[int, Field(ge=1)] = 5


class CalibrationConfig(_Section):
    """``[calibration]``: the folder holding ``lens.toml`` and ``markers.toml``, and how the
    marker centres are refined at start."""

    dir: str = "calib"
    refine_frames: Annotated[int, Field(ge=1, le=1000)] = 20
    refine_every: Annotated[int, Field(ge=1, le=100)] = 3


class ViewerConfig(_Section):
    """``[viewer]``: the viser 3D viewer."""

    enabled: bool = True
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8080


class WebConfig(_Section):
    """``[web]``: the calibration page and JSON API (aiohttp)."""

    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8081
    token: str = ""


class RecordConfig(_Section):
    """``[record]``: where live runs are recorded as dive folders."""

    enabled: bool = True
    dir: str = "dives"
    checkpoint_s: Annotated[float, Field(ge=0, le=3600)] = 5.0


class Config(_Section):
    """The whole file."""

    camera: CameraConfig = CameraConfig()
    serial: SerialConfig = SerialConfig()
    sonar: SonarConfig = SonarConfig()
    vehicle: VehicleConfig = VehicleConfig()
    water: WaterConfig = WaterConfig()
    pose: PoseConfig = PoseConfig()
    tank: TankConfig = TankConfig()
    map: MapConfig = MapConfig()
    debris: DebrisConfig = DebrisConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    viewer: ViewerConfig = ViewerConfig()
    web: WebConfig = WebConfig()
    record: RecordConfig = RecordConfig()


def _describe(err: dict[str, Any]) -> str:
    loc = [str(p) for p in err["loc"]]
    if len(loc) >= 2:
        where = f"[{loc[0]}] {'.'.join(loc[1:])}"
    elif loc:
        where = f"[{loc[0]}]" if err["type"] != "extra_forbidden" else f"top-level key {loc[0]!r}"
    else:
        where = "file"
    if err["type"] == "extra_forbidden":
        return f"{where}: unknown key"
    msg = err["msg"].removeprefix("Value error, ")
    return f"{where}: {msg} (got {err.get('input')!r})"


def parse_config(data: dict[str, Any], source: str = "config") -> Config:
    """Validate a parsed TOML table; raises :class:`ConfigError` with one line for the first
    problem (and how many more there are)."""
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        errs = exc.errors()
        more = f" (and {len(errs) - 1} more problem{'s' if len(errs) > 2 else ''})" if len(
            errs) > 1 else ""
        raise ConfigError(f"{source}: {_describe(errs[0])}{more}") from None


def load_config(path: Path | str | None) -> Config:
    """Read and validate a config file; ``None`` gives the defaults."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return parse_config(data, str(path))


def config_to_toml(cfg: Config, sections: tuple[str, ...] | None = None,
                   skip: frozenset[str] = frozenset()) -> str:
    """Render ``cfg`` (or some of its sections, without the keys in ``skip``) as TOML that
    :func:`load_config` reads back."""
    lines: list[str] = []
    for name, section in cfg:
        if sections is not None and name not in sections:
            continue
        lines.append(f"[{name}]")
        for key, value in section:
            if key not in skip:
                lines.append(f"{key} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")
