"""Control laws as plugins: each law is one module declaring a :class:`Law`, found by name
through the ``tether.law`` entry-point group (as the HAL finds its backends by name,
``agent.hal.registry``).

A law module (``agent/laws/consensus.py`` is the smallest) declares its name, the
``[controller]`` gains it reads with their defaults, the gain ``tether bench controllers``
gives it, and its velocity function::

    LAW = Law(name="consensus", velocity=velocity, gains={"gain": 1.0}, bench_gain=1.0, rank=3)

and its package lists it under the group in pyproject.toml::

    [project.entry-points."tether.law"]
    consensus = "agent.laws.consensus:LAW"

Then ``[controller] law = "consensus"`` is valid in scenario files and robot configs (the
error for an unknown name lists the registered ones), the brain runs it, and the bench
benchmarks it. Math the laws share (the potential of eq. (10), its gradient, ``cap_speed``)
lives in ``agent.control``.

Pure: no I/O, no clock; each law module is imported once, when its name is first used.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import metadata
from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator

from agent.control import cap_speed
from agent.errors import InputError
from agent.views import LocalViews

ENTRY_POINT_GROUP = "tether.law"
#: the ``[controller]`` keys that are a law's gains: k, the exponent of eq. (10), and
#: gain, K_i of eq. (12)
GAIN_KEYS = ("k", "gain")


@dataclass(frozen=True)
class LawInputs:
    """What a law's velocity depends on besides the views.

    Attributes:
        comm_range: r [m].
        k: exponent of eq. (10) (dimensionless, > 0).
        gain: K_i of eq. (12).
        max_speed: speed cap [m/s]; ``law_velocity`` caps every law's output at it, a law
            may also shape its speed with it.
        contact_distance: distance [m] at which two bodies touch (``agent.brain.contact_distance``;
            0 for point robots).
        obstacle_clearance: how far a robot's centre keeps from an obstacle's surface [m]
            (body radius plus the guard's margin).
        tick_s: the control period h [s] (a law may plan its step with it).
        max_accel: the acceleration limit the guard plans with [m/s^2] (infinite: none); a
            law may shape its speed so the robot can brake in time.
    """

    comm_range: float
    k: float
    gain: float
    max_speed: float
    contact_distance: float = 0.0
    obstacle_clearance: float = 0.0
    tick_s: float = 0.1
    max_accel: float = math.inf


#: (views, inputs) -> (N, 2) velocity [m/s] of every robot of the views, before the cap
VelocityFunction = Callable[[LocalViews, LawInputs], np.ndarray]


@dataclass(frozen=True)
class Law:
    """One control law.

    Attributes:
        name: its ``controller.law`` value (and its entry-point name).
        velocity: the law itself (``VelocityFunction``).
        gains: the gains of ``GAIN_KEYS`` it reads -> their defaults, which a ``[controller]``
            table that omits the key gets (keys it does not read keep the section's default).
        bench_gain: K_i that ``tether bench controllers`` runs it with on every scene; None:
            each scene's own ``gain``.
        rank: its place in listings (bench tables and figures, ``--laws`` default): lower
            first, then by name.
    """

    name: str
    velocity: VelocityFunction
    gains: Mapping[str, float]
    bench_gain: float | None
    rank: int = 100

    def __post_init__(self) -> None:
        unknown = set(self.gains) - set(GAIN_KEYS)
        if unknown:
            raise ValueError(f"law {self.name!r}: gains {sorted(unknown)} are not [controller] "
                             f"gains ({', '.join(GAIN_KEYS)})")
        for value in (*self.gains.values(), *([] if self.bench_gain is None else [self.bench_gain])):
            if not (isinstance(value, (int, float)) and value > 0 and math.isfinite(value)):
                raise ValueError(f"law {self.name!r}: gains must be finite and > 0, got {value!r}")


_loaded: dict[str, Law] = {}


def _registered() -> dict[str, metadata.EntryPoint]:
    """Entry-point name -> entry point of every law installed (first one wins a name)."""
    table: dict[str, metadata.EntryPoint] = {}
    for entry in metadata.entry_points(group=ENTRY_POINT_GROUP):
        table.setdefault(entry.name, entry)
    return table


def law_named(name: str) -> Law:
    """The law registered as ``name`` (its module imported on first use). InputError for an
    unknown name (listing the known ones) or a plugin that cannot be loaded."""
    law = _loaded.get(name)
    if law is not None:
        return law
    table = _registered()
    entry = table.get(name)
    if entry is None:
        known = ", ".join(law_names()) if table else "none: is tether installed (pip install -e .)?"
        raise InputError(f"unknown control law {name!r} (known: {known})")
    try:
        law = entry.load()
    except (ImportError, AttributeError) as error:
        raise InputError(f"control law {name!r}: {entry.value} cannot be loaded: {error}") from None
    if not isinstance(law, Law) or law.name != name:
        raise InputError(f"control law {name!r}: {entry.value} is not a Law named {name!r}")
    _loaded[name] = law
    return law


def law_names() -> tuple[str, ...]:
    """Every registered law, in listing order (``Law.rank``, then name)."""
    laws = [law_named(name) for name in _registered()]
    return tuple(law.name for law in sorted(laws, key=lambda law: (law.rank, law.name)))


def law_velocity(name: str, views: LocalViews, inputs: LawInputs) -> np.ndarray:
    """Velocity of the law ``name`` for every robot of ``views``, capped at
    ``inputs.max_speed`` (direction kept), (N, 2) [m/s]."""
    return cap_speed(law_named(name).velocity(views, inputs), inputs.max_speed)


def _registered_law(name: str) -> str:
    law_named(name)  # InputError (a ValueError): pydantic reports it under the key
    return name


#: A ``controller.law`` value: the name of a registered law.
LawName = Annotated[str, AfterValidator(_registered_law)]


def with_law_defaults(table: Any) -> Any:
    """A ``[controller]`` table with the defaults of its law's gains filled in where the
    table omits them (``Law.gains``); anything else (not a table, no or an unknown law:
    validation reports those) unchanged."""
    if not isinstance(table, Mapping) or not isinstance(table.get("law"), str):
        return table
    try:
        law = law_named(table["law"])
    except InputError:
        return table
    missing = {key: value for key, value in law.gains.items() if key not in table}
    return {**table, **missing} if missing else table
