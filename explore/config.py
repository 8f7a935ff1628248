"""Every constant of the simulation, SLAM, virtual map and planners, as frozen dataclasses.

Two profiles (docs/algorithm.md §14):

* ``paper`` (default): the ISRR 2019 text. 5 m sensor, 6 m border that takes no frontiers and adds
  nothing to the reward, log-odds cap at p = 0.95, EM in belief mode, the paper's absolute angle
  feature and self-loop weight 1.
* ``lab``: the authors' DRL code. 6 m sensor, 20 m border, the buggy p = 0.673 occupancy cap
  (quirk Q5), EM in oracle mode, reward over all cells, the code's heading-relative angle feature and
  self-loop weight 2.

Quirks of docs/algorithm.md §13 that we keep are named fields; their docstrings say which quirk.
Angles are stored in radians; helper constructors take degrees where the spec gives degrees.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

PROFILES = ("paper", "lab")

#: Log-odds of one occupancy hit, ln(0.7/0.3) (docs/algorithm.md §0.1).
LOGODDS_HIT = math.log(0.7 / 0.3)
#: Lower log-odds clamp, ln(0.05/0.95) (p = 0.05).
LOGODDS_MIN = math.log(0.05 / 0.95)
#: The lab code's upper clamp (quirk Q5): the probability/log-odds conversion swapped, p = 0.6728.
LOGODDS_MAX_LAB_BUG = 0.7211
#: The intended upper clamp, ln(0.95/0.05) (p = 0.95).
LOGODDS_MAX_INTENDED = math.log(0.95 / 0.05)


@dataclass(frozen=True)
class WorldConfig:
    """Map and landmark placement (docs/algorithm.md §1.1-1.3)."""

    map_size: float = 40.0
    """Side L of the square environment E = [-L/2, L/2]^2, metres."""
    border: float = 6.0
    """Extension margin m around E covered by the grids (paper 6 m; lab code 20 m, quirk Q2)."""
    landmark_density: float = 0.005
    """Landmarks per m^2; N = int(L^2 * density) (the paper's "0.5" is a typo, Q24)."""
    landmark_keepout: float = 2.0
    """No landmark closer than this to the start position, metres (rejection sampling)."""
    start_margin: float = 20.0
    """Start rule (quirk Q14): x0, y0 are integers drawn from [-X/2, X/2) with X = L/2 + start_margin
    (capped at X = L so the start stays inside E); theta0 is a whole degree in [0, 360)."""
    start_pose: tuple[float, float, float] | None = None
    """Fixed start (x, y, theta rad) instead of the start rule; must lie inside E."""

    @property
    def n_landmarks(self) -> int:
        return int(self.map_size * self.map_size * self.landmark_density)


@dataclass(frozen=True)
class SensorConfig:
    """Range-bearing sensor (docs/algorithm.md §1.4)."""

    max_range: float = 5.0
    """Maximum range, metres (paper 5 m; code 6 m, quirk Q1)."""
    min_range: float = 0.1
    """Minimum range, metres (code only, Q1)."""
    bearing_limit: float = math.radians(179.9)
    """Open bearing interval (-limit, +limit); a 0.2 degree blind wedge straight behind."""
    sigma_bearing: float = math.radians(0.5)
    sigma_range: float = 0.02


@dataclass(frozen=True)
class MotionConfig:
    """Motion model and step limits (docs/algorithm.md §1.5-1.6)."""

    sigma_xy: float = 0.1
    """Body-frame translation noise per step on x and y, metres; not scaled by length (Q11)."""
    sigma_theta: float = math.radians(0.2)
    """Rotation noise per step, radians; not scaled (Q11)."""
    max_rotation: float = math.pi
    max_translation: float = 2.0
    prior_sigmas: tuple[float, float, float] = (0.05, 0.05, math.radians(0.01))
    """Sigmas of the prior factor on x0."""
    initial_scan: tuple[tuple[float, float, float], ...] = ((1.0, 1.0, math.pi / 2),) * 4
    """The initial "360 degree" scan: four full steps that trace a diamond back to the start."""
    emit_zero_steps: bool = True
    """Planner quirk Q15: emit the zero-length translation remainder and zero rotation steps
    (each still adds full motion noise)."""


@dataclass(frozen=True)
class MapConfig:
    """Occupancy grid and virtual map (docs/algorithm.md §3)."""

    resolution: float = 2.0
    """Cell side, metres."""
    sigma0: float = 1.0
    """Initial std of a virtual landmark, metres: Sigma0 = sigma0^2 I."""
    logodds_hit: float = LOGODDS_HIT
    logodds_min: float = LOGODDS_MIN
    logodds_max: float = LOGODDS_MAX_INTENDED
    """Upper clamp: p = 0.95 in the paper profile, the lab bug 0.7211 (p = 0.6728, Q5) in lab."""
    first_view_replaces_prior: bool = True
    """Q16: a cell's first view replaces the sigma0 prior even when it is weaker."""
    estep_skip_free: bool = False
    """EM17 skipped known-free cells (p < 0.49) in the E-step; the DRL code does not (Q16)."""
    explored_low: float = 0.49
    explored_high: float = 0.6
    """A cell is explored when p < explored_low or p > explored_high (docs/algorithm.md §1.7)."""


@dataclass(frozen=True)
class FrontierConfig:
    """Frontier extraction (docs/algorithm.md §5)."""

    free_below: float = 0.45
    unknown_low: float = 0.49
    unknown_high: float = 0.51
    min_unknown_neighbours: int = 2
    random_from_all_cells: bool = False
    """Random-frontier baseline samples from all frontier cells instead of the candidate set."""


@dataclass(frozen=True)
class EMConfig:
    """EM reward (docs/algorithm.md §4)."""

    mode: Literal["belief", "oracle"] = "belief"
    """belief: noise-free prediction of mapped landmarks (paper); oracle: copy of the true
    simulator with its noise streams (lab code, Q4)."""
    reward_cells: Literal["inner", "all"] = "inner"
    """Cells summed in U and counted for f_known: inner cells only (paper) or all (code, Q3)."""
    alpha_start: float = 5.0
    alpha_end: float = 2.0
    """alpha = alpha_start - (alpha_start - alpha_end) * f_known."""
    known_below: float = 0.4
    """A cell is known for f_known when p < known_below (Q22)."""
    angle_weight: float = 0.4
    """D = sum sqrt(dx^2 + dy^2 + angle_weight * dtheta^2) (Q21)."""
    label_threshold: float = 0.95
    """Eq. (7): label 1 when the normalised reward exceeds this."""


@dataclass(frozen=True)
class GraphConfig:
    """Exploration graph and GCN (docs/algorithm.md §7-8)."""

    angle_feature: Literal["absolute", "relative"] = "absolute"
    """absolute: atan2 in (-pi, pi] (paper Eq. 11); relative: heading-relative in [0, 2pi) (code, Q7)."""
    self_loop_weight: float = 1.0
    """1 (paper) or 2 (code's improved=True, Q8)."""
    odometry_edge_epsilon: float = 0.001
    hidden: int = 1000
    dropout: float = 0.5
    positive_weight: float = 21.0
    weights: str | None = None
    """GCN weight file for the gcn policy; None takes the weights shipped for the profile."""


@dataclass(frozen=True)
class TerminationConfig:
    explored_target: float = 0.85
    """Stop when the explored fraction of inner cells exceeds this."""
    max_steps: int = 5000
    """Step cap, counted over the whole trial including the initial scan."""
    max_world_attempts: int = 100
    """Degenerate worlds (nothing mapped after the initial scan) are redrawn up to this many times;
    with 8 landmarks on 40 m about 70 % of paper-profile draws see nothing, so 10 would not do."""


@dataclass(frozen=True)
class Config:
    """The whole resolved configuration of one trial."""

    profile: str = "paper"
    world: WorldConfig = field(default_factory=WorldConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    map: MapConfig = field(default_factory=MapConfig)
    frontier: FrontierConfig = field(default_factory=FrontierConfig)
    em: EMConfig = field(default_factory=EMConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    termination: TerminationConfig = field(default_factory=TerminationConfig)

    def __post_init__(self) -> None:
        validate(self)

    def with_map_size(self, map_size: float) -> Config:
        return dataclasses.replace(self, world=dataclasses.replace(self.world, map_size=float(map_size)))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: Most cells the grid (and the virtual map on it) may have. The largest map the CLI takes (1000 m,
#: the lab's 20 m border, 2 m cells) has 270,400; a million is about four times that. Above it one
#: step's virtual-map rebuild and the EM's forward simulations (a copy of the map per candidate) grow
#: into seconds and gigabytes: 0.01 m cells on 40 m would be 27 million cells.
MAX_GRID_CELLS = 1_000_000
#: Largest |em.alpha_start|, |em.alpha_end|, em.angle_weight: the reward U_0 - U_a - alpha D_a must
#: stay finite (alpha = 1e308 times a path cost is inf, and the normalised rewards NaN); past 1e6 the
#: path cost alone decides, so a larger value means nothing more.
MAX_EM_WEIGHT = 1e6


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")


def _within(name: str, value: float, lo: float, hi: float, why: str = "") -> None:
    if not (isinstance(value, (int, float)) and lo <= value <= hi):
        raise ValueError(f"{name} must be in [{lo:g}, {hi:g}]{why}, got {value!r}")


def grid_cells_per_side(map_size: float, border: float, resolution: float) -> int:
    """Cells per side of the grid over the extended map (``explore.geometry.Grid.n`` uses this)."""
    return int(math.floor((map_size + 2 * border) / resolution + 1e-9))


def validate(cfg: Config) -> None:  # noqa: C901 (one rule per constant, each with its reason: a list, not logic)
    """Raise ``ValueError`` naming the first impossible field."""
    if cfg.profile not in PROFILES:
        raise ValueError(f"profile must be one of {', '.join(PROFILES)}, got {cfg.profile!r}")
    w, s, m = cfg.world, cfg.sensor, cfg.map
    _positive("world.map_size", w.map_size)
    if not (math.isfinite(w.border) and w.border >= 0):
        raise ValueError(f"world.border must be >= 0, got {w.border!r}")
    _positive("world.landmark_density", w.landmark_density)
    if w.n_landmarks < 1:
        raise ValueError(
            f"world.landmark_density {w.landmark_density} gives no landmark on a {w.map_size} m map"
        )
    # a start can be the centre of E, where a keep-out of half the diagonal covers all of E and the
    # rejection sampling of the landmarks never ends; up to L/2 (the inscribed disc) at least
    # 1 - pi/4 = 21 % of E stays open whatever the start, so the sampling ends after a few batches
    _within("world.landmark_keepout", w.landmark_keepout, 0.0, w.map_size / 2,
            f" (half the {w.map_size:g} m map: a larger keep-out can cover the map around a central start)")
    if w.start_pose is not None:
        x, y = w.start_pose[0], w.start_pose[1]
        half = w.map_size / 2
        if not (-half <= x <= half and -half <= y <= half):
            raise ValueError(f"world.start_pose ({x}, {y}) lies outside the map [-{half}, {half}]^2")
    _positive("sensor.max_range", s.max_range)
    if not (0 <= s.min_range < s.max_range):
        raise ValueError(f"sensor.min_range must be in [0, max_range), got {s.min_range!r}")
    _positive("sensor.sigma_bearing", s.sigma_bearing)
    _positive("sensor.sigma_range", s.sigma_range)
    _positive("motion.sigma_xy", cfg.motion.sigma_xy)
    _positive("motion.sigma_theta", cfg.motion.sigma_theta)
    _positive("motion.max_translation", cfg.motion.max_translation)
    _positive("motion.max_rotation", cfg.motion.max_rotation)  # the planner splits turns into steps of it
    for i, sigma in enumerate(cfg.motion.prior_sigmas):  # the prior's information is 1 / sigma^2
        _positive(f"motion.prior_sigmas[{i}]", sigma)
    if not cfg.motion.initial_scan:  # the first decision needs the map of at least one step
        raise ValueError("motion.initial_scan must hold at least one step")
    # beyond pi every bearing is seen, at 0 none is (every world would be degenerate)
    _within("sensor.bearing_limit", s.bearing_limit, math.nextafter(0.0, 1.0), math.pi)
    _positive("map.resolution", m.resolution)
    _positive("map.sigma0", m.sigma0)
    n = grid_cells_per_side(w.map_size, w.border, m.resolution)
    if n < 1:
        raise ValueError(f"map.resolution {m.resolution} is larger than the whole map")
    if n * n > MAX_GRID_CELLS:
        raise ValueError(f"the grid of a {w.map_size:g} m map with world.border {w.border:g} and map.resolution "
                         f"{m.resolution:g} has {n * n:,} cells, more than the {MAX_GRID_CELLS:,} allowed")
    # a range past the grid's diagonal sees nothing more, and its sensor stencil ((2 r / res)^2 cells
    # per pose) would outgrow the grid: 1e6 m needs 10^12 cells
    diagonal = math.sqrt(2) * (w.map_size + 2 * w.border)
    if s.max_range > diagonal:
        raise ValueError(f"sensor.max_range {s.max_range:g} is longer than the grid's diagonal ({diagonal:.4g} m)")
    _within("map.explored_low", m.explored_low, 0.0, 1.0)
    _within("map.explored_high", m.explored_high, m.explored_low, 1.0, " (explored_low to 1)")
    if not (m.logodds_min < 0 < m.logodds_max):
        raise ValueError("map.logodds_min must be < 0 < map.logodds_max")
    if cfg.em.mode not in ("belief", "oracle"):
        raise ValueError(f"em.mode must be belief or oracle, got {cfg.em.mode!r}")
    if cfg.em.reward_cells not in ("inner", "all"):
        raise ValueError(f"em.reward_cells must be inner or all, got {cfg.em.reward_cells!r}")
    for name in ("alpha_start", "alpha_end"):
        _within(f"em.{name}", getattr(cfg.em, name), -MAX_EM_WEIGHT, MAX_EM_WEIGHT)
    _within("em.angle_weight", cfg.em.angle_weight, 0.0, MAX_EM_WEIGHT)  # under a square root
    if cfg.graph.angle_feature not in ("absolute", "relative"):
        raise ValueError(f"graph.angle_feature must be absolute or relative, got {cfg.graph.angle_feature!r}")
    if not (0 < cfg.termination.explored_target <= 1):
        raise ValueError("termination.explored_target must be in (0, 1]")
    if cfg.termination.max_steps < 1:
        raise ValueError("termination.max_steps must be >= 1")
    if cfg.termination.max_world_attempts < 1:
        raise ValueError("termination.max_world_attempts must be >= 1")


def make_config(profile: str = "paper", map_size: float = 40.0) -> Config:
    """The named profile at the given map size."""
    if profile == "paper":
        cfg = Config(profile="paper")
    elif profile == "lab":
        cfg = Config(
            profile="lab",
            world=WorldConfig(border=20.0),
            sensor=SensorConfig(max_range=6.0),
            map=MapConfig(logodds_max=LOGODDS_MAX_LAB_BUG),
            em=EMConfig(mode="oracle", reward_cells="all"),
            graph=GraphConfig(angle_feature="relative", self_loop_weight=2.0),
        )
    else:
        raise ValueError(f"profile must be one of {', '.join(PROFILES)}, got {profile!r}")
    return cfg.with_map_size(map_size)


#: The sections of a Config that ``override`` may change (``profile`` is chosen by name, and the map
#: size by the run's map sizes).
SECTIONS = tuple(f.name for f in dataclasses.fields(Config) if f.name != "profile")
#: Fields that no override may set, with what to use instead.
NOT_OVERRIDABLE = {("world", "map_size"): "the run's map sizes (--map-sizes)"}


def section_fields(section: str) -> dict[str, Any]:
    """Field name -> type of one section (ValueError naming the known sections if there is none)."""
    if section not in SECTIONS:
        raise ValueError(f"unknown config section {section!r}; known: {', '.join(SECTIONS)}")
    cls = typing.get_type_hints(Config)[section]
    return typing.get_type_hints(cls)


def _coerce(tp: Any, value: Any, where: str) -> Any:  # noqa: C901 (debt: the type coercion of --set values; to split by type)
    """``value`` as type ``tp`` (a field annotation), or ValueError naming ``where``. Integers are
    taken for floats; nothing else is converted (no bool for a number, no number for a string)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and (value is None or (isinstance(value, str) and value.lower() == "none")):
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, where)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(errors[0] if errors else f"{where}: cannot take {value!r}")
    if origin is Literal:
        if value not in args:
            raise ValueError(f"{where} must be one of {', '.join(map(str, args))}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ValueError(f"{where} must have {len(args)} items, got {len(value)}")
        return tuple(_coerce(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{where} must be a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{where} must be a string, got {value!r}")
        return value
    raise ValueError(f"{where} cannot be set")  # a field type this function does not know


def override(cfg: Config, changes: Mapping[str, Mapping[str, Any]]) -> Config:
    """``cfg`` with ``changes[section][field] = value``: every key must exist, every value must have
    the field's type (``_coerce``), and the result passes ``validate``; otherwise ValueError naming
    the key (``section.field``). Angles are radians, as stored."""
    out = cfg
    for section, values in changes.items():
        fields = section_fields(section)
        if not isinstance(values, Mapping):
            raise ValueError(f"config section {section!r} must be a table of fields, got {values!r}")
        new = {}
        for name, value in values.items():
            where = f"{section}.{name}"
            if name not in fields:
                raise ValueError(f"unknown config key {where!r}; {section} has: {', '.join(fields)}")
            if (section, name) in NOT_OVERRIDABLE:
                raise ValueError(f"{where} cannot be set here: use {NOT_OVERRIDABLE[section, name]}")
            new[name] = _coerce(fields[name], value, where)
        out = dataclasses.replace(out, **{section: dataclasses.replace(getattr(out, section), **new)})
    return out
