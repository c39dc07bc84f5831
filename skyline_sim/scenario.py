"""Scenario TOML files: what the vehicle does, the world, sensors, faults, duration, seed.

    [scenario] name, duration_s, seed
    [motion]   keyframes = [[t_s, roll_deg, pitch_deg, yaw_deg], ...]   (linear)
               profile = "sine" | "ramp" | "random", axis = "roll" | "pitch" | "mixed",
               rate_deg_s, amplitude_deg, start_static_s
    [vehicle]  altitude_m, speed_m_s, turn_rate_deg_s, turn_period_s, climb_rate_m_s,
               vibration_m_s2, gust_m_s2, coordinated
    [world]    terrain, terrain_seed, clouds, haze, sun_elevation_deg, sun_azimuth_deg, water
    [autopilot] enabled, rate_hz, vel_noise_m_s, yaw_noise_deg, rate_noise_rad_s, delay_ms (a flight
               controller on the gimbal's MAVLink link: skyline_sim/autopilot.py)
    [control]  mode = "stabilize" | "hold" | "neutral", roll_deg, pitch_deg (setpoint)
    [camera]   enabled, width, height, rate_hz, fovy_deg, exposure_s
    [sensors]  emulator overrides (see skyline_sim/devices/*: noise scales, offsets)
    [realism]  profile = "ideal" | "field", and any drawn error fixed (skyline_sim/realism.py)
    [[faults]] t_s, kind, duration_s (kinds: skyline_sim/faults.py)
Unknown sections or keys are errors, with the file name in the message.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10 (JetPack 6): the same parser, as a package
    import tomli as tomllib

from skyline_sim.realism import RealismConfig, parse_realism
from skyline_sim.terrain import WorldConfig

SCENARIO_DIR = Path(__file__).with_name("scenarios")


class ScenarioError(ValueError):
    pass


@dataclass(frozen=True)
class MotionConfig:
    keyframes: tuple[tuple[float, float, float, float], ...] = ()
    profile: str = "none"  # none | sine | ramp | random
    axis: str = "roll"  # roll | pitch | mixed
    rate_deg_s: float = 0.0
    amplitude_deg: float = 0.0
    start_static_s: float = 0.0  # the profile starts after this long at rest (thesis protocol)


@dataclass(frozen=True)
class VehicleConfig:
    altitude_m: float = 400.0  # above the terrain datum (z = 0)
    speed_m_s: float = 0.0
    turn_rate_deg_s: float = 0.0
    turn_period_s: float = 0.0  # 0: constant turn; else S-turns with this period
    climb_rate_m_s: float = 0.0
    vibration_m_s2: float = 0.0  # broadband airframe vibration at the IMU, RMS
    gust_m_s2: float = 0.0  # low-frequency turbulence acceleration, RMS
    coordinated: bool = True  # bank into turns: roll = atan(v·ω/g)


@dataclass(frozen=True)
class AutopilotConfig:
    """The vehicle's flight controller, as the gimbal sees it over MAVLink: its EKF's
    attitude and NED velocity in AUTOPILOT_STATE_FOR_GIMBAL_DEVICE (skyline_sim/autopilot.py)."""

    enabled: bool = False
    rate_hz: int = 50  # PX4 sends 286 at 50 Hz to a gimbal device
    vel_noise_m_s: float = 0.1  # white noise on each velocity axis (a GNSS-aided EKF)
    yaw_noise_deg: float = 0.5
    rate_noise_rad_s: float = 0.002  # on the yaw rate (the EKF's bias-corrected gyro)
    delay_ms: float = 20.0  # estimate age when it reaches the gimbal


@dataclass(frozen=True)
class ControlConfig:
    mode: str = "stabilize"
    roll_deg: float = 0.0
    pitch_deg: float = 0.0


@dataclass(frozen=True)
class CameraConfig:
    enabled: bool = True
    width: int = 320
    height: int = 240
    rate_hz: int = 20
    fovy_deg: float = 48.8  # Raspberry Pi camera v2 vertical FOV
    exposure_s: float = 0.008
    log_every: int = 20  # log one frame in N as CompressedImage


@dataclass(frozen=True)
class Fault:
    t_s: float
    kind: str
    duration_s: float = 0.0
    params: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class Scenario:
    name: str = "unnamed"
    duration_s: float = 10.0
    seed: int = 0
    motion: MotionConfig = MotionConfig()
    vehicle: VehicleConfig = VehicleConfig()
    world: WorldConfig = WorldConfig()
    control: ControlConfig = ControlConfig()
    autopilot: AutopilotConfig = AutopilotConfig()
    camera: CameraConfig = CameraConfig()
    sensors: tuple[tuple[str, Any], ...] = ()
    faults: tuple[Fault, ...] = ()
    source: str = ""
    params: tuple[tuple[str, Any], ...] = field(default=())  # firmware param overrides
    realism: RealismConfig = RealismConfig()

    def with_overrides(self, **kw: Any) -> Scenario:
        return replace(self, **kw)


_SECTIONS = {
    "motion": MotionConfig,
    "vehicle": VehicleConfig,
    "world": WorldConfig,
    "control": ControlConfig,
    "autopilot": AutopilotConfig,
    "camera": CameraConfig,
}


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    names = {f.name: f for f in fields(cls)}
    kw = {}
    for k, v in data.items():
        if k not in names:
            raise ScenarioError(f"{where}: unknown key {k!r} (allowed: {', '.join(names)})")
        if k == "keyframes":
            try:
                v = tuple(tuple(float(x) for x in row) for row in v)
            except (TypeError, ValueError):
                raise ScenarioError(f"{where}: keyframes must be lists of numbers") from None
            if any(len(r) != 4 for r in v):
                raise ScenarioError(
                    f"{where}: each keyframe is [t_s, roll_deg, pitch_deg, yaw_deg]"
                )
            if any(b[0] <= a[0] for a, b in zip(v, v[1:])):
                raise ScenarioError(f"{where}: keyframe times must increase")
        kw[k] = v
    try:
        return cls(**kw)
    except (TypeError, ValueError) as e:
        raise ScenarioError(f"{where}: {e}") from None


def load_scenario(path_or_name: str | Path) -> Scenario:
    """Load a scenario by path, or by name from skyline_sim/scenarios/."""
    p, data = read_scenario_file(path_or_name)
    return parse_scenario(data, str(p))


def read_scenario_file(path_or_name: str | Path) -> tuple[Path, dict[str, Any]]:
    """The file of a scenario (a path, or a name in skyline_sim/scenarios/) and its TOML tables."""
    return read_named_toml(path_or_name, SCENARIO_DIR, ScenarioError, "scenario")


def read_named_toml(
    path_or_name: str | Path, folder: Path, error: type[Exception], what: str
) -> tuple[Path, dict[str, Any]]:
    """A TOML file given by path, or by name (no suffix) in `folder`, and its tables;
    `error` (naming `what`) when it is missing or not TOML."""
    p = Path(path_or_name)
    if not p.exists() and not p.suffix:
        p = folder / f"{p.name}.toml"
    if not p.exists():
        raise error(f"{what} not found: {path_or_name}")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise error(f"{p}: not valid TOML: {e}") from None
    return p, data


def parse_scenario(data: dict[str, Any], where: str = "<scenario>") -> Scenario:
    allowed = {"scenario", "faults", "sensors", "params", "realism", *_SECTIONS}
    for k in data:
        if k not in allowed:
            raise ScenarioError(f"{where}: unknown section [{k}]")
    head = dict(data.get("scenario", {}))
    kw: dict[str, Any] = {"source": where}
    for k in list(head):
        if k not in ("name", "duration_s", "seed"):
            raise ScenarioError(f"{where}: [scenario] unknown key {k!r}")
    kw["name"] = str(head.get("name", Path(where).stem))
    kw["duration_s"] = float(head.get("duration_s", 10.0))
    kw["seed"] = int(head.get("seed", 0))
    if kw["duration_s"] <= 0:
        raise ScenarioError(f"{where}: duration_s must be > 0")
    for sec, cls in _SECTIONS.items():
        if sec in data:
            kw[sec] = _build(cls, data[sec], f"{where} [{sec}]")
    m = kw.get("motion", MotionConfig())
    if m.profile not in ("none", "sine", "ramp", "random"):
        raise ScenarioError(f"{where} [motion]: profile must be none|sine|ramp|random")
    if m.axis not in ("roll", "pitch", "mixed"):
        raise ScenarioError(f"{where} [motion]: axis must be roll|pitch|mixed")
    if m.profile in ("sine", "ramp") and (m.rate_deg_s <= 0 or m.amplitude_deg <= 0):
        raise ScenarioError(f"{where} [motion]: {m.profile} needs rate_deg_s and amplitude_deg > 0")
    c = kw.get("control", ControlConfig())
    if c.mode not in ("stabilize", "hold", "neutral", "retract"):
        raise ScenarioError(f"{where} [control]: mode must be stabilize|hold|neutral|retract")
    ap = kw.get("autopilot", AutopilotConfig())
    if ap.enabled and not (0 < ap.rate_hz <= 200 and 200 % ap.rate_hz == 0):
        raise ScenarioError(f"{where} [autopilot]: rate_hz must divide 200")
    if min(ap.vel_noise_m_s, ap.yaw_noise_deg, ap.rate_noise_rad_s, ap.delay_ms) < 0:
        raise ScenarioError(f"{where} [autopilot]: noise and delay must be >= 0")
    cam = kw.get("camera", CameraConfig())
    if 200 % cam.rate_hz:
        raise ScenarioError(f"{where} [camera]: rate_hz must divide 200")
    faults = []
    for i, f in enumerate(data.get("faults", [])):
        f = dict(f)
        try:
            t, kind = float(f.pop("t_s")), str(f.pop("kind"))
        except KeyError as e:
            raise ScenarioError(f"{where} [[faults]] #{i}: missing {e}") from None
        dur = float(f.pop("duration_s", 0.0))
        faults.append(Fault(t, kind, dur, tuple(sorted(f.items()))))
    kw["faults"] = tuple(faults)
    kw["sensors"] = tuple(sorted(data.get("sensors", {}).items()))
    kw["params"] = tuple(data.get("params", {}).items())
    kw["realism"] = parse_realism(data.get("realism", {}), where, ScenarioError)
    return Scenario(**kw)
