"""Scenario configuration: one TOML file describes a run.

The file is decoded with msgspec into frozen structs, so unknown keys, wrong types and out-of-range values
are rejected at load time with an error that names the file, the key path and what was expected.
``--set dotted.key=value`` overrides go through the same decoder. All quantities are SI; the unit is part
of the field name wherever it could be ambiguous.

Defaults describe a 1:43-scale car (wheelbase 6 cm, body enclosed by a 5 cm-radius circle, steering limit
about 26 degrees) on a lab track with a 0.6 m wide lane.
"""

from __future__ import annotations

import logging
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
import numpy as np
from msgspec import Meta, Struct

from common.errors import ConfigError
from deploy import scenario_dir

log = logging.getLogger(__name__)

#: The bundled scenarios (``--scenario NAME``): package data, so an installed wheel has them too.
SCENARIO_DIR = scenario_dir()

Pos = Annotated[float, Meta(gt=0.0)]
NonNeg = Annotated[float, Meta(ge=0.0)]
Frac = Annotated[float, Meta(ge=0.0, lt=1.0)]
Coord = Annotated[float, Meta(ge=-1e6, le=1e6)]  # a position (m)
Weight = Annotated[float, Meta(gt=0.0, le=1e9)]  # a cost weight

# Hostile-input bounds that hold for every key (the fields add their own).
MAX_DEPTH = 12  # nesting of tables and arrays (the deepest real key, track.centreline_points.N.M, is 4)
MAX_LIST_ITEMS = 100_000
MAX_ABS_FLOAT = 1e9
MAX_ABS_INT = 2**53
MAX_OVERRIDE_CHARS = 10_000
MAX_SCENARIO_BYTES = 16 * 1024 * 1024

DEFAULT_LANE_WIDTH_M = 0.6
MAX_SEGMENTS = 10_000
MAX_CARS = 64
MAX_OBSTACLES = 1000
MAX_CENTRELINE_POINTS = 100_000
MAX_TRACK_STATIONS = 50_000  # about 1 km at the default 2 cm resolution; bounds a track's memory (~30 MB)


class _Base(Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    pass


class TrackSegment(_Base):
    """One piece of a track centreline: a straight of ``length_m`` or an arc of ``radius_m`` turning by
    ``angle_deg`` (positive = left, counter-clockwise)."""

    kind: Literal["straight", "arc"]
    length_m: Annotated[float, Meta(ge=0.0, le=10_000.0)] = 0.0
    radius_m: Annotated[float, Meta(ge=0.0, le=10_000.0)] = 0.0
    angle_deg: Annotated[float, Meta(ge=-360.0, le=360.0)] = 0.0


class TrackConfig(_Base):
    """Closed circuit, from one of two sources:

    * ``segments``: straights and arcs starting at ``start_xy_m`` with heading ``start_heading_rad``, a lane
      ``lane_width_m`` wide (default 0.6 m) centred on the centreline;
    * ``centreline_csv``: a measured centreline in the F1TENTH / TUM racetrack format
      (``# x_m, y_m, w_tr_right_m, w_tr_left_m``, one row per point, the loop closed from the last point to
      the first), the path relative to the scenario file. Every length of the file is multiplied by
      ``scale`` (10/43 turns a 1:10 F1TENTH circuit into 1:43). The lane is the file's per-point right/left
      widths unless ``lane_width_m`` is given (then constant, in metres after scaling). The points are
      smoothed by a periodic smoothing spline for point noise ``smoothing_m`` (RMS, metres after scaling;
      default: estimated from the points; 0: interpolate) and resampled every ``resolution_m``. The loader
      reads the file into ``centreline_points`` (file units), so a scenario sent over the bus carries the
      circuit with it; the points may also be given inline.

    The lane's two edges are the track boundaries, cut into ``boundary_segment_m`` pieces for the barrier
    functions.
    """

    segments: Annotated[list[TrackSegment], Meta(max_length=MAX_SEGMENTS)] = []
    centreline_csv: Annotated[str, Meta(max_length=4096)] | None = None
    centreline_points: Annotated[list[tuple[float, float, float, float]], Meta(max_length=MAX_CENTRELINE_POINTS)] = []
    scale: Annotated[float, Meta(gt=0.0, le=1000.0)] = 1.0
    smoothing_m: Annotated[float, Meta(ge=0.0, le=10.0)] | None = None
    lane_width_m: Annotated[float, Meta(gt=0.1, le=5.0)] | None = None
    start_xy_m: tuple[Coord, Coord] = (0.0, 0.0)
    start_heading_rad: Annotated[float, Meta(ge=-100.0, le=100.0)] = 0.0
    resolution_m: Annotated[float, Meta(gt=0.001, le=0.2)] = 0.02
    boundary_segment_m: Annotated[float, Meta(gt=0.001, le=0.5)] = 0.04
    closure_tolerance_m: Annotated[float, Meta(gt=0.0, le=10.0)] = 0.01

    @property
    def from_centreline(self) -> bool:
        """True for a track from centreline points (a file or inline), False for segments."""
        return bool(self.centreline_points)

    @property
    def segment_lane_width_m(self) -> float:
        """Lane width of a segments track (``lane_width_m``, default 0.6 m)."""
        return DEFAULT_LANE_WIDTH_M if self.lane_width_m is None else self.lane_width_m


class ObstacleConfig(_Base):
    """A circular obstacle, placed either in track coordinates (``s_frac`` of a lap along the centreline
    plus ``offset_m`` to the left) or at absolute ``x_m``, ``y_m``."""

    radius_m: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.035
    s_frac: Frac | None = None
    offset_m: Annotated[float, Meta(ge=-100.0, le=100.0)] = 0.0
    x_m: Coord | None = None
    y_m: Coord | None = None


class VehicleParams(_Base):
    """Geometry, input limits and dynamics of one car (the plant and the controller's model share them).

    The car does not follow its speed command at once: the speed obeys v' = clip((v_cmd - v) / speed_lag_s,
    -brake_max_mps2, accel_max_mps2) and the steering angle delta' = (delta_cmd - delta) / steer_lag_s.
    The defaults are estimates for a 1:43 chassis (rear DC motor through a TB6612FNG H-bridge, micro servo):
    about 0.1 s motor time constant, 2.5 m/s^2 of acceleration, 3 m/s^2 of braking before the rear wheels
    slip, a servo that moves 0.45 rad in about 0.1 s. Measure your car with ``python -m services.carid``.
    ``ideal = true`` is the thesis' setting: speed and steering follow the command at once, no limits.
    """

    wheelbase_m: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.06
    body_radius_m: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.05
    delta_max_rad: Annotated[float, Meta(gt=0.0, lt=1.5)] = 0.45
    v_min_mps: Annotated[float, Meta(ge=-20.0, le=20.0)] = 0.0
    v_max_mps: Annotated[float, Meta(gt=0.0, le=20.0)] = 0.8
    omega_max_radps: Annotated[float, Meta(gt=0.0, le=1000.0)] = 8.0
    accel_max_mps2: Annotated[float, Meta(gt=0.0, le=1000.0)] = 2.5
    brake_max_mps2: Annotated[float, Meta(gt=0.0, le=1000.0)] = 3.0
    speed_lag_s: Annotated[float, Meta(ge=0.0, le=60.0)] = 0.1
    steer_lag_s: Annotated[float, Meta(ge=0.0, le=60.0)] = 0.05
    ideal: bool = False


class CarConfig(_Base):
    """One car: id (used in bus keys), marker colour, start pose in track coordinates, reference speed."""

    id: Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]{1,32}$")]
    color: Annotated[str, Meta(max_length=32)] = "red"
    start_s_frac: Frac = 0.0
    start_offset_m: Annotated[float, Meta(ge=-100.0, le=100.0)] = 0.0
    v_ref_mps: Annotated[float, Meta(ge=0.0, le=20.0)] = 0.4
    path_offset_m: Annotated[float, Meta(ge=-100.0, le=100.0)] = 0.0


class ControllerParams(_Base):
    """Parameters of the safety controller (thesis ch. 4 and 6).

    ``mode``: ``cbf`` centre-distance barrier + path follower (eq. 4.2); ``ihocbf`` integral high-order CBF
    (eq. 4.3); ``lookahead`` lookahead-point barrier + path follower (sec. 4.2); ``clf_cbf`` the
    CLF-CBF-QP (sec. 4.3). Class-K function alpha(h) = alpha_p * sign(h) * |h|**alpha_q.
    ``path_following = false`` drops the path follower and the CLF: u_nom = (v_ref, 0) (thesis fig. 4.14).
    ``avoidance``: ``plan`` makes the nominal go round obstacles and slower cars (a lateral offset chosen per
    obstacle before the barrier has to act); ``barrier`` is the thesis' nominal on the reference line, the
    barriers alone avoid. ``model``: ``declared`` keeps the car inside the set from which braking at the
    declared limit avoids everything (stopping distance in every barrier); ``ideal`` is the thesis' controller,
    which assumes the car stops at once. ``solver``: the QP solver for the QPs without a closed-form optimum:
    ``active_set`` (default) the project's compiled dual active-set method (services.controller.qp_kernel),
    called inside the compiled controller step; ``daqp`` DAQP's dual active set through Python; ``osqp`` ADMM.
    The default was chosen by benchmarks/bench_controller.py: no failure on the feasible captured QPs (as
    DAQP), a third of DAQP's time per solve through Python and under half a microsecond inside the step, and
    6-11 % more closed-loop car-steps per second on four_cars than DAQP (side by side, two runs).
    """

    mode: Literal["cbf", "ihocbf", "lookahead", "clf_cbf"] = "clf_cbf"
    path_following: bool = True
    avoidance: Literal["plan", "barrier"] = "plan"
    model: Literal["declared", "ideal"] = "declared"
    solver: Literal["active_set", "daqp", "osqp"] = "active_set"
    alpha_p: Annotated[float, Meta(gt=0.0, le=1000.0)] = 3.0
    alpha_q: Annotated[float, Meta(gt=0.0, le=5.0)] = 1.0
    ihocbf_alpha1: Annotated[float, Meta(gt=0.0, le=1000.0)] = 2.0
    ihocbf_alpha2: Annotated[float, Meta(gt=0.0, le=1000.0)] = 2.0
    ihocbf_accel_gain: Annotated[float, Meta(gt=0.0, le=1000.0)] = 4.0
    lookahead_m: Annotated[float, Meta(ge=0.0, le=2.0)] = 0.04
    lookahead_inflation: bool = True
    margin_m: Annotated[float, Meta(ge=0.0, le=2.0)] = 0.01
    w_v: Weight = 2000.0
    w_omega: Weight = 1.0
    clf_eps: Annotated[float, Meta(gt=0.0, le=1e6)] = 2.0
    p_slack: Weight = 100.0
    q_x: Annotated[float, Meta(ge=0.0, le=1e8)] = 1.0
    q_y: Annotated[float, Meta(ge=0.0, le=1e8)] = 50.0
    q_theta: Annotated[float, Meta(ge=0.0, le=1e8)] = 1.0
    omega_nominal: Literal["zero", "reference"] = "reference"
    car_barrier: Literal["static", "relative_velocity"] = "relative_velocity"
    sensing_radius_m: Annotated[float, Meta(gt=0.0, le=100.0)] = 0.3
    max_boundary_rows: Annotated[int, Meta(ge=0, le=200)] = 10
    follower: Literal["pure_pursuit", "stanley"] = "pure_pursuit"
    follower_lookahead_m: Annotated[float, Meta(gt=0.0, le=100.0)] = 0.25
    stanley_gain: Annotated[float, Meta(gt=0.0, le=1000.0)] = 2.0
    solver_eps: Annotated[float, Meta(gt=0.0, le=1e-2)] = 1e-9
    solver_max_iter: Annotated[int, Meta(ge=10, le=100000)] = 4000
    check_tolerance: Annotated[float, Meta(gt=0.0, le=1.0)] = 1e-6


class SimParams(_Base):
    """Closed-loop simulation: fixed step, plant non-idealities, termination and metrics."""

    dt_s: Annotated[float, Meta(gt=0.0, le=0.02)] = 0.01
    duration_s: Annotated[float, Meta(gt=0.0, le=86_400.0)] | None = None
    seed: Annotated[int, Meta(ge=0, le=2**53)] = 0
    # The simulated car's lags; unset means vehicle.speed_lag_s / vehicle.steer_lag_s. They describe the car,
    # so the controller is told them too (controller.model = "ideal" runs a controller that is not).
    speed_lag_s: Annotated[float, Meta(ge=0.0, le=60.0)] | None = None
    steer_lag_s: Annotated[float, Meta(ge=0.0, le=60.0)] | None = None
    steer_quantization_rad: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.0
    pose_noise_m: Annotated[float, Meta(ge=0.0, le=10.0)] = 0.0
    heading_noise_rad: Annotated[float, Meta(ge=0.0, le=10.0)] = 0.0
    # Sim-to-real effects of the real-time simulator (services.sim without --inprocess).
    state_period_s: Annotated[float, Meta(gt=0.0, le=10.0)] | None = (
        None  # state publication period (default dt_s); 1/30 emulates a 30 fps camera
    )
    state_delay_ms: Annotated[float, Meta(ge=0.0, le=60_000.0)] = (
        0.0  # age of each state when published (acquisition -> processing done)
    )
    state_drop_prob: Annotated[float, Meta(ge=0.0, lt=1.0)] = 0.0
    heading_from_displacement: bool = False  # the thesis' camera: atan2 of consecutive measured positions
    cmd_latency_ms: Annotated[float, Meta(ge=0.0, le=60_000.0)] = 0.0  # command received -> applied to the car
    watchdog_timeout_ms: Annotated[float, Meta(gt=0.0, le=60_000.0)] = (
        200.0  # car-side: no valid command for this long -> brake to a stop
    )
    trapped_window_s: Annotated[float, Meta(gt=0.0, le=3600.0)] = 4.0
    trapped_progress_m: Annotated[float, Meta(ge=0.0, le=100.0)] = 0.03
    stop_when_done: bool = True
    laps: Annotated[int, Meta(ge=1, le=100)] = 1


class TrustParams(_Base):
    """How receivers judge what arrives on the bus (``[trust]``; services.controller, services.sim and the
    BLE bridge). A sender's stamp is compared with the receiver's clock at receipt: one more than
    ``max_future_ms`` ahead or ``max_past_ms`` behind is dropped and counted; a source whose stamps stay
    off by one consistent amount (within ``resync_spread_ms``) for ``resync_after_ms`` is re-synchronised
    (its clock stepped or it restarted on another host). A sequence number more than ``max_seq_jump``
    ahead of the source's last one is dropped as forged."""

    max_future_ms: Annotated[float, Meta(ge=0.0, le=60_000.0)] = 50.0
    max_past_ms: Annotated[float, Meta(gt=0.0, le=600_000.0)] = 1000.0
    resync_after_ms: Annotated[float, Meta(gt=0.0, le=60_000.0)] = 500.0
    resync_spread_ms: Annotated[float, Meta(gt=0.0, le=60_000.0)] = 50.0
    max_seq_jump: Annotated[int, Meta(ge=1, le=2**32)] = 1000


class Scenario(_Base):
    """A whole run: track, obstacles, cars, vehicle, controller and simulation parameters."""

    name: Annotated[str, Meta(max_length=256)]
    track: TrackConfig
    cars: Annotated[list[CarConfig], Meta(max_length=MAX_CARS)]
    description: Annotated[str, Meta(max_length=10_000)] = ""
    obstacles: Annotated[list[ObstacleConfig], Meta(max_length=MAX_OBSTACLES)] = []
    vehicle: VehicleParams = VehicleParams()
    controller: ControllerParams = ControllerParams()
    sim: SimParams = SimParams()
    trust: TrustParams = TrustParams()


# ---------------------------------------------------------------------------------------------------------
# Loading


def _path_from_msgspec(msg: str) -> tuple[str, str]:
    """Split a msgspec error ``"Expected `int`, got `str` - at `$.a[0].b`"`` into (key path, message)."""
    if " - at `$" in msg:
        text, _, rest = msg.partition(" - at `$")
        path = rest.rstrip("`").lstrip(".")
        path = path.replace("[", ".").replace("]", "")
        return path or "<root>", text
    return "<root>", msg


def resolve_scenario_path(name_or_path: str) -> Path:
    """A bundled scenario name (``lab``) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError(f"{name_or_path}: scenario file not found")
        return p
    bundled = SCENARIO_DIR / f"{name_or_path}.toml"
    if bundled.is_file():
        return bundled
    names = ", ".join(sorted(q.stem for q in SCENARIO_DIR.glob("*.toml")))
    raise ConfigError(f"unknown scenario '{name_or_path}': not a file, and not one of the bundled scenarios ({names})")


def _short(text: str, limit: int = 60) -> str:
    """``text`` cut to ``limit`` characters for messages (a hostile value may be megabytes long)."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _bracket_depth(text: str) -> int:
    """Deepest nesting of [] and {} in a TOML value, ignoring brackets inside quoted strings."""
    depth = deepest = 0
    quote = ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``dotted.key=value``; the value is read as a TOML value (number, bool, string, array), falling
    back to a bare string, so ``controller.mode=cbf`` and ``controller.alpha_p=5`` both work."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {_short(text)!r}: expected KEY=VALUE, e.g. controller.alpha_p=5")
    parts = key.split(".")
    if any(not p for p in parts):
        raise ConfigError(f"--set {_short(text)!r}: empty part in key path '{_short(key)}'")
    if len(parts) > MAX_DEPTH:
        raise ConfigError(f"--set {_short(text)!r}: key path '{_short(key)}' deeper than {MAX_DEPTH} levels")
    raw = raw.strip()
    if len(raw) > MAX_OVERRIDE_CHARS:
        raise ConfigError(
            f"--set {_short(text)!r}: key '{_short(key)}': value longer than {MAX_OVERRIDE_CHARS} characters"
        )
    if _bracket_depth(raw) > MAX_DEPTH:
        raise ConfigError(f"--set {_short(text)!r}: key '{_short(key)}': value nested deeper than {MAX_DEPTH} levels")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    except ValueError:  # an integer too long to convert (Python's 4300-digit limit)
        raise ConfigError(
            f"--set {_short(text)!r}: key '{_short(key)}': a number too long to read ({len(raw)} characters)"
        ) from None
    return parts, value


def apply_override(data: dict[str, Any], parts: list[str], value: Any, origin: str) -> None:
    """Set ``data[parts[0]][parts[1]]... = value`` in place; list items are addressed by index."""
    node: Any = data
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        where = ".".join(parts[: i + 1])
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ConfigError(f"{origin}: key path '{where}': expected a list index below {len(node)}")
            idx = int(part)
            if last:
                node[idx] = value
            else:
                node = node[idx]
        elif isinstance(node, dict):
            if last:
                node[part] = value
            else:
                node = node.setdefault(part, {})
        else:
            raise ConfigError(f"{origin}: key path '{where}': '{'.'.join(parts[:i])}' is not a table")


def _struct_at(path: str) -> type | None:
    """The Struct type found by following ``path`` (``controller`` or ``cars.0``) from Scenario."""
    import typing

    tp: Any = Scenario
    for part in path.split(".") if path and path != "<root>" else []:
        if part.isdigit():
            continue
        hints = typing.get_type_hints(tp) if isinstance(tp, type) and issubclass(tp, Struct) else {}
        if part not in hints:
            return None
        tp = hints[part]
        while (
            typing.get_origin(tp) in (list, typing.Union) or str(typing.get_origin(tp)) == "<class 'types.UnionType'>"
        ):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            tp = args[0]
    return tp if isinstance(tp, type) and issubclass(tp, Struct) else None


def scenario_from_dict(data: dict[str, Any], origin: str) -> Scenario:
    """Validate a plain dict into a :class:`Scenario`; errors name ``origin`` and the key path."""
    return _decode(data, origin)[0]


def check_values(data: Any, origin: str) -> None:
    """Reject what no field can sensibly hold, whatever the schema: nesting deeper than ``MAX_DEPTH``,
    lists longer than ``MAX_LIST_ITEMS``, non-finite floats, floats beyond +-``MAX_ABS_FLOAT`` and
    integers beyond +-``MAX_ABS_INT``. Iterative (an explicit stack), so depth cannot overflow Python's."""
    stack: list[tuple[Any, str, int]] = [(data, "", 0)]
    while stack:
        node, path, depth = stack.pop()
        where = path or "<root>"
        if depth > MAX_DEPTH:
            raise ConfigError(f"{origin}: key '{_short(where)}': nested deeper than {MAX_DEPTH} levels")
        if isinstance(node, dict):
            stack.extend((v, f"{path}.{k}" if path else str(k), depth + 1) for k, v in node.items())
        elif isinstance(node, list | tuple):
            if len(node) > MAX_LIST_ITEMS:
                raise ConfigError(f"{origin}: key '{where}': more than {MAX_LIST_ITEMS} items")
            rows = [v for v in node if isinstance(v, list | tuple)]
            flat = node and all(type(v) is float for v in node)
            table = node and len(rows) == len(node) and all(r and all(type(x) is float for x in r) for r in rows)
            if (flat or table) and len({len(r) for r in rows}) <= 1:  # numbers only: check them at once
                arr = np.asarray(node, dtype=float).reshape(len(node), -1)
                ok = np.isfinite(arr) & (np.abs(arr) <= MAX_ABS_FLOAT)
                if not ok.all():
                    i, j = (int(v) for v in np.argwhere(~ok)[0])
                    stack.append((node[i] if flat else node[i][j], f"{path}.{i}" if flat else f"{path}.{i}.{j}", depth))
                continue
            stack.extend((v, f"{path}.{i}", depth + 1) for i, v in enumerate(node))
        elif isinstance(node, bool):
            continue
        elif isinstance(node, int):
            if abs(node) > MAX_ABS_INT:
                digits = int((abs(node).bit_length() - 1) * math.log10(2))  # floor(log10) or one less
                digits += 1 + (abs(node) >= 10 ** (digits + 1))
                raise ConfigError(
                    f"{origin}: key '{where}': expected an integer of magnitude <= 2**53, got {digits} digits"
                )
        elif isinstance(node, float):
            if not math.isfinite(node):
                raise ConfigError(f"{origin}: key '{where}': expected a finite number, got {node}")
            if abs(node) > MAX_ABS_FLOAT:
                raise ConfigError(
                    f"{origin}: key '{where}': expected a number of magnitude <= {MAX_ABS_FLOAT:g}, got {node:g}"
                )


def _decode(data: dict[str, Any], origin: str) -> tuple[Scenario, tuple[str, ...]]:
    """Validate ``data``; returns the scenario and the track builder's notes (e.g. folds trimmed)."""
    check_values(data, origin)
    try:
        scenario = msgspec.convert(data, Scenario, strict=False)
    except msgspec.ValidationError as exc:
        path, msg = _path_from_msgspec(str(exc))
        if msg.startswith("Object contains unknown field `"):
            name = msg.split("`")[1]
            tp = _struct_at(path)
            known = f" (expected one of: {', '.join(tp.__struct_fields__)})" if tp is not None else ""
            key = name if path == "<root>" else f"{path}.{name}"
            raise ConfigError(f"{origin}: key '{key}': unknown key{known}") from None
        if msg.startswith("Invalid enum value"):
            import typing

            parent, _, name = path.rpartition(".")
            tp = _struct_at(parent)
            hint = typing.get_type_hints(tp).get(name) if tp is not None else None
            choices = [a for a in typing.get_args(hint) if isinstance(a, str)] if hint is not None else []
            if choices:
                msg = f"{msg}; expected one of: {', '.join(choices)}"
        if msg.startswith("Object missing required field `"):
            name = msg.split("`")[1]
            key = name if path == "<root>" else f"{path}.{name}"
            raise ConfigError(f"{origin}: key '{key}': missing (required)") from None
        raise ConfigError(f"{origin}: key '{path}': {msg}") from None
    check_values(msgspec.to_builtins(scenario), origin)  # every float of the struct, defaults included
    _check_consistency(scenario, origin)
    return scenario, _check_track(scenario, origin)


def load_scenario(name_or_path: str, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Load a bundled scenario or TOML file and apply ``--set`` overrides."""
    path = resolve_scenario_path(name_or_path)
    try:
        size = path.stat().st_size
        if size > MAX_SCENARIO_BYTES:
            raise ConfigError(f"{path}: file is {size} bytes; a scenario may be at most {MAX_SCENARIO_BYTES}")
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{path}: not valid TOML: arrays or tables nested too deep") from None
    except ValueError as exc:  # an integer too long to convert (Python's 4300-digit limit)
        raise ConfigError(f"{path}: not valid TOML: {str(exc).split(';')[0]}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    data.setdefault("name", path.stem)
    origin = str(path)
    for text in overrides:
        parts, value = parse_override(text)
        if parts == ["track", "centreline_csv"] and isinstance(data.get("track"), dict):
            data["track"].pop("segments", None)  # a circuit file given on the command line replaces them
        apply_override(data, parts, value, f"{origin} (--set {_short(text)})")
    if overrides:
        origin = f"{path} with --set {' '.join(_short(t) for t in overrides)}"
    _read_centreline(data, path.parent, origin)
    scenario, notes = _decode(data, origin)
    for note in notes:
        log.warning("%s: %s", scenario.track.centreline_csv or origin, note)
    return scenario


def _read_centreline(data: dict[str, Any], base: Path, origin: str) -> None:
    """Read ``track.centreline_csv`` (relative to ``base``, the scenario's folder) into
    ``track.centreline_points``; the path is stored resolved."""
    track = data.get("track")
    if not isinstance(track, dict) or "centreline_csv" not in track:
        return
    from common.centreline import CentrelineFileError, read_centreline_csv  # local: imports common.track

    value = track["centreline_csv"]
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{origin}: key 'track.centreline_csv': expected the path of a centreline CSV file")
    if track.get("centreline_points"):
        raise ConfigError(f"{origin}: key 'track.centreline_points': give either centreline_csv or centreline_points")
    p = Path(value).expanduser()
    p = (p if p.is_absolute() else base / p).resolve()
    if not p.is_file():
        raise ConfigError(f"{origin}: key 'track.centreline_csv': file not found: {p}")
    try:
        rows = read_centreline_csv(p, MAX_CENTRELINE_POINTS)
    except CentrelineFileError as exc:
        line = f" (line {exc.line})" if exc.line is not None else ""
        raise ConfigError(f"{p}: row {exc.row}{line}: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from None
    track["centreline_csv"] = str(p)
    track["centreline_points"] = rows


def _track_length_estimate_m(t: TrackConfig) -> float:
    """Centreline length before building: segment lengths, or the scaled polygon of the points."""
    if t.from_centreline:
        p = [(r[0], r[1]) for r in t.centreline_points]
        return t.scale * sum(math.dist(a, b) for a, b in zip(p, p[1:] + p[:1], strict=True))
    return sum(g.length_m if g.kind == "straight" else g.radius_m * math.radians(abs(g.angle_deg)) for g in t.segments)


def _check_track(s: Scenario, origin: str) -> tuple[str, ...]:
    """Build the track (so a bad circuit is a config error, not a crash later) and check the cars' start
    offsets against the lane at their start stations. Returns the builder's notes."""
    from common.track import TrackError, build_track  # local: common.track imports this module

    t = s.track
    try:
        tr = build_track(t)
    except TrackError as exc:
        if t.centreline_csv is not None:
            where = f"{t.centreline_csv}: row {exc.row}"
        elif t.from_centreline:
            where = f"{origin}: key 'track.centreline_points.{(exc.row or 1) - 1}'"
        else:
            where = f"{origin}: key 'track.segments'"
        raise ConfigError(f"{where}: {exc}") from None
    body = s.vehicle.body_radius_m
    for i, car in enumerate(s.cars):
        hl, hr = tr.half_widths(int(car.start_s_frac * tr.n))
        if not -(hr - body) <= car.start_offset_m <= hl - body:
            raise ConfigError(
                f"{origin}: key 'cars.{i}.start_offset_m': expected {-(hr - body):.3f} <= offset <= "
                f"{hl - body:.3f} m so the car starts inside the lane"
            )
    return tr.notes


def _check_consistency(s: Scenario, origin: str) -> None:
    """Cross-field checks that a per-field constraint cannot express."""
    v = s.vehicle
    if v.v_min_mps > v.v_max_mps:
        raise ConfigError(f"{origin}: key 'vehicle.v_min_mps': expected <= vehicle.v_max_mps ({v.v_max_mps})")
    if not s.cars:
        raise ConfigError(f"{origin}: key 'cars': expected at least one car")
    seen: set[str] = set()
    for i, car in enumerate(s.cars):
        if car.id in seen:
            raise ConfigError(f"{origin}: key 'cars.{i}.id': duplicate car id '{car.id}'")
        seen.add(car.id)
        if car.v_ref_mps > v.v_max_mps:
            raise ConfigError(
                f"{origin}: key 'cars.{i}.v_ref_mps': expected <= vehicle.v_max_mps ({v.v_max_mps}), "
                f"got {car.v_ref_mps}"
            )
    for i, ob in enumerate(s.obstacles):
        by_track = ob.s_frac is not None
        absolute = ob.x_m is not None or ob.y_m is not None
        if by_track == absolute or (absolute and (ob.x_m is None or ob.y_m is None)):
            raise ConfigError(f"{origin}: key 'obstacles.{i}': expected either s_frac (+ offset_m) or both x_m and y_m")
    t = s.track
    if t.segments and (t.centreline_points or t.centreline_csv is not None):
        raise ConfigError(f"{origin}: key 'track': give either segments or centreline_csv, not both")
    if not t.segments and not t.centreline_points:
        if t.centreline_csv is not None:
            raise ConfigError(
                f"{origin}: key 'track.centreline_csv': the file was not read (load_scenario reads it into "
                "track.centreline_points)"
            )
        raise ConfigError(f"{origin}: key 'track.segments': missing (required): give segments or centreline_csv")
    if t.segments:
        for key, value, default in (("scale", t.scale, 1.0), ("smoothing_m", t.smoothing_m, None)):
            if value != default:
                raise ConfigError(f"{origin}: key 'track.{key}': applies to centreline_csv tracks only")
    length = _track_length_estimate_m(t)
    if length / t.resolution_m > MAX_TRACK_STATIONS:
        raise ConfigError(
            f"{origin}: key 'track': the circuit is {length:.4g} m long, {length / t.resolution_m:.3g} stations at "
            f"resolution_m = {t.resolution_m} (at most {MAX_TRACK_STATIONS}; a coarser resolution_m or a smaller "
            "scale)"
        )
    lane = t.segment_lane_width_m
    for i, seg in enumerate(t.segments):
        if seg.kind == "straight" and seg.length_m <= 0:
            raise ConfigError(f"{origin}: key 'track.segments.{i}.length_m': expected > 0 for a straight")
        if seg.kind == "arc" and (seg.radius_m <= 0 or seg.angle_deg == 0):
            raise ConfigError(
                f"{origin}: key 'track.segments.{i}': expected radius_m > 0 and angle_deg != 0 for an arc"
            )
        if seg.kind == "arc" and seg.radius_m <= lane / 2:
            raise ConfigError(
                f"{origin}: key 'track.segments.{i}.radius_m': expected > lane_width_m/2 "
                f"({lane / 2:.3f} m) so the inner boundary does not fold"
            )
    total_turn = sum(seg.angle_deg for seg in t.segments if seg.kind == "arc")
    if t.segments and not math.isclose(abs(total_turn), 360.0, abs_tol=1e-6):
        raise ConfigError(f"{origin}: key 'track.segments': arcs must turn by +-360 degrees in all, got {total_turn}")


def replace(scenario: Scenario, **sections: Any) -> Scenario:
    """Return a copy with some sections replaced, e.g. ``replace(s, controller={'alpha_p': 5.0})``;
    dict values update the existing section field by field, and the result is validated."""
    data = msgspec.to_builtins(scenario)
    for key, value in sections.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key].update(value)
        else:
            data[key] = msgspec.to_builtins(value)
    return scenario_from_dict(data, f"scenario '{scenario.name}'")


def to_json(scenario: Scenario) -> bytes:
    """Encode a scenario (for the bus and for summaries)."""
    return msgspec.json.encode(scenario)


def from_json(payload: bytes) -> Scenario:
    """Decode a scenario encoded by :func:`to_json`, validating it."""
    if len(payload) > MAX_SCENARIO_BYTES:
        raise ConfigError(f"scenario payload: {len(payload)} bytes, at most {MAX_SCENARIO_BYTES}")
    try:
        scenario = msgspec.json.decode(payload, type=Scenario)
    except msgspec.ValidationError as exc:
        path, msg = _path_from_msgspec(str(exc))
        raise ConfigError(f"scenario payload: key '{path}': {msg}") from None
    except msgspec.DecodeError as exc:
        raise ConfigError(f"scenario payload: {exc}") from None
    check_values(msgspec.to_builtins(scenario), "scenario payload")
    return scenario
