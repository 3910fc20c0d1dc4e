"""Agent types: footprint, motion limits and the positioning sensor's error model (paper §3.1).

"If in the MAS the agents are inhomogeneous (with different construction and measuring system)
then each type of agents should have their own navigation area." An `AgentSpec` declares a type:

    radius_m        the footprint (a disc)
    motion          `spline.MotionLimits`: v_max, acceleration, deceleration, orientation-change time
    sensor          the positioning sensor's error model, a `sonar.SonarConfig` (for the simulated
                    agents: the very sonar they scan with)
    k_sigma         how many standard deviations of range error the area of navigation covers

The error of navigation is *derived* from the sensor model, not assumed (`navigation_type`):

    absolute_error_m      = k · range_noise_m                     (σ of the range at zero range)
    relative_error        = k · range_noise_per_m                 (σ grows per metre of range)
    corner_zone_m         = corner_radius_m                       (where the sonar's false corner
                            echoes happen)
    corner_error_m        = k · σ_s · corner_radius_m              (a reading in the zone is, with
                            probability p = corner_echo_prob, a phantom at d·U(0.5, 1): its
                            shortfall s·d, s = 0 w.p. 1 − p and U(0, ½) w.p. p, has
                            σ_s² = p/12 − p²/16; a fix taken in the zone ranges on the corner from
                            at most the zone's radius)
    corner_relative_error = 0

Gross errors (specular misses at non-perpendicular incidence returning max range or a multipath
echo, outer noise) are outliers a localiser with 16 ranges rejects, and the cone's nearest-echo
geometry is what a localiser against the map predicts too; they do not enter e(x). With the
default sonar and k = 3: absolute 0.03 m, relative 0.03 m/m, corner zone 0.5 m with +0.132 m.

Built-in types (`BUILTIN_TYPES`): `sim` (the simulated agents of `corridor up`: radius 0.25 m,
1 m/s), `small` (0.2 m, 1.2 m/s) and `large` (0.3 m, 0.8 m/s, slower to accelerate and turn), all
with the default sonar. Files of agent types are read by `corridor.agent_types_io`; this module
turns the parsed mapping into specs and validates it (`specs_from_mapping`).

A fleet mix is `name:count[,name:count...]` (`parse_mix`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from corridor.traffic.navarea import AgentType, NavigationAreaError
from corridor.traffic.sonar import SonarConfig
from corridor.traffic.spline import MotionLimits, SplineError

DEFAULT_K_SIGMA = 3.0
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


class AgentTypeError(ValueError):
    """An agent type or a fleet mix is malformed: the message names the type and the field."""


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentSpec:
    """One agent type: footprint, motion limits and positioning sensor (see the module docstring)."""

    name: str
    radius_m: float
    motion: MotionLimits = field(default_factory=lambda: MotionLimits(v_max_mps=1.0))
    sensor: SonarConfig = field(default_factory=SonarConfig)
    k_sigma: float = DEFAULT_K_SIGMA
    corner_angle_deg: float = 40.0

    def __post_init__(self) -> None:
        if not _NAME.match(self.name):
            raise AgentTypeError(f"agent type name must be 1-32 letters, digits, '_' or '-', got {self.name!r}")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise AgentTypeError(f"agent type {self.name!r}: radius_m must be positive, got {self.radius_m}")
        if not (math.isfinite(self.k_sigma) and self.k_sigma > 0):
            raise AgentTypeError(f"agent type {self.name!r}: k_sigma must be positive, got {self.k_sigma}")
        try:
            self.navigation_type()
        except NavigationAreaError as error:
            raise AgentTypeError(str(error)) from None

    @property
    def diameter_m(self) -> float:
        return 2.0 * self.radius_m

    def navigation_type(self) -> AgentType:
        """The navarea error model of this type, derived from its sensor (module docstring)."""
        return navigation_type_from_sensor(
            name=self.name, radius_m=self.radius_m, sensor=self.sensor, k_sigma=self.k_sigma,
            corner_angle_deg=self.corner_angle_deg,
        )  # fmt: skip


def phantom_sigma_per_m(corner_echo_prob: float) -> float:
    """σ of the phantom shortfall per metre of range: shortfall s·d, s = 0 w.p. 1 − p, U(0, ½) w.p. p."""
    p = corner_echo_prob
    return math.sqrt(max(p / 12.0 - p * p / 16.0, 0.0))


def navigation_type_from_sensor(
    *, name: str, radius_m: float, sensor: SonarConfig, k_sigma: float = DEFAULT_K_SIGMA, corner_angle_deg: float = 40.0
) -> AgentType:
    """e(x)'s parameters from a range sensor's error model (module docstring)."""
    return AgentType(
        name=name,
        radius_m=radius_m,
        absolute_error_m=k_sigma * sensor.range_noise_m,
        relative_error=k_sigma * sensor.range_noise_per_m,
        corner_error_m=k_sigma * phantom_sigma_per_m(sensor.corner_echo_prob) * sensor.corner_radius_m,
        corner_relative_error=0.0,
        corner_zone_m=sensor.corner_radius_m,
        corner_angle_deg=corner_angle_deg,
    )


BUILTIN_TYPES: dict[str, AgentSpec] = {
    "sim": AgentSpec(name="sim", radius_m=0.25, motion=MotionLimits(v_max_mps=1.0)),
    "small": AgentSpec(name="small", radius_m=0.2, motion=MotionLimits(v_max_mps=1.2)),
    "large": AgentSpec(
        name="large", radius_m=0.3, motion=MotionLimits(v_max_mps=0.8, accel_mps2=0.5, decel_mps2=0.5, turn_time_s=2.0)
    ),
}


# ---------------------------------------------------------------------------------------------
# Parsing (the mapping a YAML/JSON file holds; reading the file is corridor.agent_types_io's job)

_MOTION_KEYS = frozenset(f.name for f in fields(MotionLimits))
_SENSOR_KEYS = frozenset(f.name for f in fields(SonarConfig))
_TYPE_KEYS = frozenset({"radius_m", "motion", "sensor", "k_sigma", "corner_angle_deg", "base"})


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise AgentTypeError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _section(value: Any, allowed: frozenset[str], where: str) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise AgentTypeError(f"{where} must be a mapping, got {type(value).__name__}")
    unknown = sorted(str(k) for k in value if k not in allowed)
    if unknown:
        raise AgentTypeError(f"{where}: unknown field(s) {', '.join(unknown)} (known: {', '.join(sorted(allowed))})")
    return dict(value)


def spec_from_mapping(name: str, body: Any, *, known: Mapping[str, AgentSpec] | None = None) -> AgentSpec:
    """One type from its mapping; `base: NAME` starts from a known type (default: `sim`)."""
    where = f"agent type {name!r}"
    data = _section(body, _TYPE_KEYS, where)
    pool = BUILTIN_TYPES if known is None else known
    base_name = data.get("base", "sim")
    if not isinstance(base_name, str) or base_name not in pool:
        raise AgentTypeError(f"{where}: base must name a known type ({', '.join(sorted(pool))}), got {base_name!r}")
    base = pool[base_name]
    motion = base.motion
    if "motion" in data:
        values = _section(data["motion"], _MOTION_KEYS, f"{where} motion")
        motion_kwargs = {k: _number(v, f"{where} motion.{k}") for k, v in values.items()}
        try:
            motion = MotionLimits(**{**_as_kwargs(base.motion, _MOTION_KEYS), **motion_kwargs})
        except SplineError as error:
            raise AgentTypeError(f"{where}: {error}") from None
    sensor = base.sensor
    if "sensor" in data:
        values = _section(data["sensor"], _SENSOR_KEYS, f"{where} sensor")
        sensor_kwargs: dict[str, Any] = {}
        for key, value in values.items():
            number = _number(value, f"{where} sensor.{key}")
            if key in ("n_sensors", "rays_per_beam"):
                if number != int(number):
                    raise AgentTypeError(f"{where} sensor.{key} must be an integer, got {value!r}")
                sensor_kwargs[key] = int(number)
            else:
                sensor_kwargs[key] = number
        try:
            sensor = SonarConfig(**{**_as_kwargs(base.sensor, _SENSOR_KEYS), **sensor_kwargs})
        except ValueError as error:
            raise AgentTypeError(f"{where} sensor: {error}") from None
    return AgentSpec(
        name=name,
        radius_m=_number(data.get("radius_m", base.radius_m), f"{where} radius_m"),
        motion=motion,
        sensor=sensor,
        k_sigma=_number(data.get("k_sigma", base.k_sigma), f"{where} k_sigma"),
        corner_angle_deg=_number(data.get("corner_angle_deg", base.corner_angle_deg), f"{where} corner_angle_deg"),
    )


def _as_kwargs(value: Any, keys: frozenset[str]) -> dict[str, Any]:
    return {key: getattr(value, key) for key in keys}


def specs_from_mapping(document: Any) -> dict[str, AgentSpec]:
    """The types of a parsed file `{types: {name: {...}, ...}}`, added to (or overriding) the
    built-in ones. Raises AgentTypeError naming the type and field that is wrong."""
    data = _section(document, frozenset({"types"}), "agent-type file")
    types = data.get("types")
    if not isinstance(types, Mapping) or not types:
        raise AgentTypeError("agent-type file: 'types' must be a non-empty mapping of name → type")
    specs = dict(BUILTIN_TYPES)
    for name, body in types.items():
        if not isinstance(name, str):
            raise AgentTypeError(f"agent-type file: type names must be strings, got {name!r}")
        specs[name] = spec_from_mapping(name, body, known=specs)
    return specs


def spec_to_mapping(spec: AgentSpec) -> dict[str, Any]:
    """The mapping `spec_from_mapping` reads back into the same spec (every field written)."""
    return {
        "radius_m": spec.radius_m,
        "motion": _as_kwargs(spec.motion, _MOTION_KEYS),
        "sensor": _as_kwargs(spec.sensor, _SENSOR_KEYS),
        "k_sigma": spec.k_sigma,
        "corner_angle_deg": spec.corner_angle_deg,
    }


@dataclass(frozen=True, slots=True, kw_only=True)
class FleetMix:
    """How many agents of each type, in the order given (`small:4,large:2`)."""

    counts: tuple[tuple[str, int], ...]

    @property
    def n_agents(self) -> int:
        return sum(count for _, count in self.counts)

    @property
    def type_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.counts)

    def assign(self, agent_ids: list[str]) -> dict[str, str]:
        """agent id → type name: the first `count` ids get the first type, and so on."""
        if len(agent_ids) != self.n_agents:
            raise AgentTypeError(f"the mix has {self.n_agents} agents, {len(agent_ids)} ids given")
        out: dict[str, str] = {}
        ids = iter(agent_ids)
        for name, count in self.counts:
            for _ in range(count):
                out[next(ids)] = name
        return out


def parse_mix(text: str, *, known: Mapping[str, AgentSpec] | None = None) -> FleetMix:
    """`name:count[,name:count...]`, each name a known type, each count ≥ 1, no name twice."""
    pool = BUILTIN_TYPES if known is None else known
    counts: list[tuple[str, int]] = []
    for part in text.replace(" ", "").split(","):
        name, sep, count_text = part.partition(":")
        if not sep or not name or not count_text.isdigit() or int(count_text) < 1:
            raise AgentTypeError(f"a fleet mix is name:count[,name:count...] with counts >= 1, got {text!r}")
        if name not in pool:
            raise AgentTypeError(f"unknown agent type {name!r} in the mix (known: {', '.join(sorted(pool))})")
        if any(name == seen for seen, _ in counts):
            raise AgentTypeError(f"agent type {name!r} appears twice in the mix {text!r}")
        counts.append((name, int(count_text)))
    return FleetMix(counts=tuple(counts))
