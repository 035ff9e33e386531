"""Every Zenoh key expression the project uses, in one place.

Layout (``PREFIX`` = ``up2speed``)::

    up2speed/car/{car_id}/state        CarState          sim or perception -> controller, monitor
    up2speed/car/{car_id}/cmd          CarCommand        controller -> sim or actuator
    up2speed/car/{car_id}/timing       TimingRecord      actuator side -> monitor/benchmarks
    up2speed/car/{car_id}/status       ControllerStatus  controller -> monitor
    up2speed/car/{car_id}/controller   liveliness token held by the car's controller
    up2speed/car/{car_id}/truth        CarState          sim -> synthetic camera (true pose)
    up2speed/car/{car_id}/actuation    ActuatorOutput    BLE bridge -> sim (what the car does)
    up2speed/car/{car_id}/bridge       ServiceStatus     BLE bridge -> monitor
    up2speed/world/scenario            ScenarioAnnouncement
    up2speed/world/states              WorldStates       sim or perception -> controllers (neighbours)
    up2speed/world/status              ServiceStatus     sim -> monitor

A car id is 1-64 characters from ``A-Z a-z 0-9 _ . -``: it becomes one key chunk, so ``/``, ``*``,
``$``, ``#``, ``?`` and whitespace are refused with a ValueError naming the id.
"""

from __future__ import annotations

import re

PREFIX = "up2speed"

CAR_ID_MAX_LEN = 64
#: Regular expression a car id must match (also enforced when decoding messages).
CAR_ID_PATTERN = r"^[A-Za-z0-9_.\-]{1,64}$"
_CAR_ID_RE = re.compile(CAR_ID_PATTERN)

_CAR = f"{PREFIX}/car"
_WORLD = f"{PREFIX}/world"

# Last chunk of each per-car key; parse_car_id accepts only these.
_CAR_TOPICS = ("state", "cmd", "timing", "status", "controller", "truth", "actuation", "bridge")


def validate_car_id(car_id: str) -> str:
    """Return ``car_id`` unchanged if valid, else raise ValueError saying what is wrong."""
    if not isinstance(car_id, str):
        raise ValueError(f"car id must be a string, got {type(car_id).__name__} {car_id!r}")
    if car_id == "":
        raise ValueError("car id must not be empty")
    if len(car_id) > CAR_ID_MAX_LEN:
        raise ValueError(f"car id {car_id!r} is {len(car_id)} characters long; the maximum is {CAR_ID_MAX_LEN}")
    if _CAR_ID_RE.match(car_id) is None:
        bad = sorted({c for c in car_id if not re.match(r"[A-Za-z0-9_.\-]", c)})
        raise ValueError(
            f"car id {car_id!r} contains {', '.join(repr(c) for c in bad)}; "
            "allowed are letters, digits, '_', '.' and '-'"
        )
    return car_id


def car_state(car_id: str) -> str:
    """Key of one car's CarState stream."""
    return f"{_CAR}/{validate_car_id(car_id)}/state"


def car_cmd(car_id: str) -> str:
    """Key of one car's CarCommand stream."""
    return f"{_CAR}/{validate_car_id(car_id)}/cmd"


def car_timing(car_id: str) -> str:
    """Key of one car's TimingRecord stream."""
    return f"{_CAR}/{validate_car_id(car_id)}/timing"


def car_status(car_id: str) -> str:
    """Key of one car's ControllerStatus stream."""
    return f"{_CAR}/{validate_car_id(car_id)}/status"


def car_truth(car_id: str) -> str:
    """Key of one car's true pose (CarState) from the simulator, for a synthetic camera; controllers do
    not subscribe to it."""
    return f"{_CAR}/{validate_car_id(car_id)}/truth"


def car_actuation(car_id: str) -> str:
    """Key of one car's ActuatorOutput stream (what the car's actuators are doing)."""
    return f"{_CAR}/{validate_car_id(car_id)}/actuation"


def car_bridge_status(car_id: str) -> str:
    """Key of one car's BLE bridge status (ServiceStatus)."""
    return f"{_CAR}/{validate_car_id(car_id)}/bridge"


def controller_liveliness(car_id: str) -> str:
    """Liveliness token key held by the controller of ``car_id`` while it runs."""
    return f"{_CAR}/{validate_car_id(car_id)}/controller"


def world_scenario() -> str:
    """Key of the ScenarioAnnouncement."""
    return f"{_WORLD}/scenario"


def world_states() -> str:
    """Key of the WorldStates stream (every car's state of one sample, for the controllers' neighbours)."""
    return f"{_WORLD}/states"


def world_status() -> str:
    """Key of the world (simulator) status."""
    return f"{_WORLD}/status"


def all_car_states() -> str:
    """Pattern matching every car's state key."""
    return f"{_CAR}/*/state"


def all_car_cmds() -> str:
    """Pattern matching every car's command key."""
    return f"{_CAR}/*/cmd"


def all_car_timings() -> str:
    """Pattern matching every car's timing key."""
    return f"{_CAR}/*/timing"


def all_car_statuses() -> str:
    """Pattern matching every car's controller-status key."""
    return f"{_CAR}/*/status"


def all_car_bridge_statuses() -> str:
    """Pattern matching every car's BLE bridge status key."""
    return f"{_CAR}/*/bridge"


def all_car_truths() -> str:
    """Pattern matching every car's true-pose key."""
    return f"{_CAR}/*/truth"


def all_car_actuations() -> str:
    """Pattern matching every car's actuation key."""
    return f"{_CAR}/*/actuation"


def all_controller_liveliness() -> str:
    """Pattern matching every controller liveliness token."""
    return f"{_CAR}/*/controller"


def everything() -> str:
    """Pattern matching every project key (for monitors/recorders)."""
    return f"{PREFIX}/**"


def parse_car_id(key: str) -> str:
    """Car id of a per-car key such as ``up2speed/car/c1/state`` -> ``"c1"``.

    Raises ValueError if ``key`` is not ``up2speed/car/<id>/<topic>`` with one of the topics above.
    """
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != PREFIX or parts[1] != "car" or parts[3] not in _CAR_TOPICS:
        raise ValueError(f"key {key!r} is not a per-car key {_CAR}/<car_id>/<{'|'.join(_CAR_TOPICS)}>")
    try:
        return validate_car_id(parts[2])
    except ValueError as e:
        raise ValueError(f"key {key!r}: {e}") from None
