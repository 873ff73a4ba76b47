"""Robot configuration (a TOML file per robot) and how a simulated agent is configured from a
scenario file.

A robot config (see ``docs/robot-config.example.toml``)::

    id = "r1"
    swarm = "yard"
    tick_s = 0.1
    [hal]            backend = "sim-single-integrator"  + [hal.options] for the backend
    [swarm_params]   comm_range, hysteresis, robot_radius, sensing_range
    [controller]     law, k, gain, max_speed, guard, margin
    [transport]      mode, connect, listen, multicast_scouting, lease_s, [transport.tls]
    [[obstacles]]    a known map (optional)

``[swarm_params]``, ``[controller]`` and ``[[obstacles]]`` are the models of ``agent.schema``,
the same as a scenario file's ``[swarm]``, ``[controller]`` and ``[[obstacles]]``.
Everything is validated by pydantic; a bad file raises ``agent.errors.InputError`` naming
the file and the key. Units: metres, seconds, radians.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, Mapping

import numpy as np
from pydantic import Field, ValidationError, model_validator

from agent.brain import ControllerSettings, settings_from_tables
from agent.cpu_latency import MAX_CPU_LATENCY_US
from agent.errors import InputError, describe_validation_error, read_toml_file
from agent.identity import TrustConfig
from agent.messages import ROBOT_ID_PATTERN
from agent.ranges import Tick, bounded
from agent.schema import (
    ControllerParameters,
    ObstacleDisk,
    Section,
    SwarmParameters,
    obstacle_arrays,
)
from agent.transport import FaultConfig, TransportConfig

if TYPE_CHECKING:
    from agent.scenario import Scenario

Name = Annotated[str, Field(pattern=ROBOT_ID_PATTERN)]

# A scenario's robots publish at phases spread evenly over this share of the time between
# the previous step's start and the tick's start (AgentConfig.publish_phase).
PUBLISH_SPREAD = 0.8


def initial_pose_for(backend: str, position: tuple[float, float], heading: float) -> list[float]:
    """The HAL ``initial_pose`` [x_m, y_m, heading_rad] that puts the backend's controlled
    point (the law's q_i, what a scenario's ``position`` means) at ``position``: the axle
    sits the P3DX ``lookahead_m`` behind it along ``heading``, except for point robots."""
    from agent.hal.registry import resolve_backend

    x, y = float(position[0]), float(position[1])
    if not resolve_backend(backend).point_robot:
        from agent.hal.params import load_params

        lookahead = load_params().lookahead_m
        x, y = x - lookahead * math.cos(heading), y - lookahead * math.sin(heading)
    return [x, y, float(heading)]


class HalSection(Section):
    """``[hal]``: backend name (as python-can names interfaces) and its options table."""

    backend: str = "sim-single-integrator"
    options: dict[str, Any] = Field(default_factory=dict)


class AgentConfig(Section):
    """Everything one agent process needs.

    Timing: tick k starts at wall time ``t0 + k * tick_s / time_scale`` (``t0`` epoch
    seconds; 0 aligns ticks to the epoch, so robots agree on tick numbers without talking,
    given synchronised clocks). The robot's own clock (state ``t``, sim backends) runs
    ``time_scale`` times faster than the wall clock from ``t0``.
    """

    id: Name
    swarm: Name
    tick_s: Tick = 0.1
    gather_fraction: bounded(0.0, 1.0, low_open=True, high_open=True) = 0.4
    """Gather deadline as a fraction of the tick (0.4 h: docs/design.md, One tick)."""
    publish_phase: bounded(-1.0, 1.0, low_open=True, high_open=True) = 0.0
    """When this robot reads its HAL and publishes its tick-k state, as a fraction of the tick
    from the tick's start: ``t0 + (k + publish_phase) h``, between the previous step's start
    and the gather deadline, ``-(1 - gather_fraction) < publish_phase < gather_fraction``.
    The state says where the step in progress ends (at the gather deadline), which is the
    same whenever it is read, so robots of one swarm can publish at different phases: a
    scenario spreads them over ``PUBLISH_SPREAD`` of the tick before its start, so robots
    sharing CPUs or a radio channel do not all send at the same instant. Deadline, steps and
    tick numbers stay on the shared grid."""
    stale_after_ticks: bounded(1, 10_000, "ticks", integer=True) = 5
    """A linked neighbour with no state this many ticks -> hold."""
    startup_ticks: bounded(0, 10_000, "ticks", integer=True) = 100
    """Before its first move a robot holds until it has heard every peer once and every link
    is confirmed, at most this many ticks (initial links use d < r, later ones d < r - omega)."""
    expected_peers: tuple[Name, ...] = ()
    """Robots to hear once before the first move, even before discovery finds them (a
    scenario: every other robot). Without it, a peer whose session comes up late (lossy
    links) is missed at start-up, and a pair at r - omega < d < r never links."""
    follow: Literal["reach", "all"] = "reach"
    """Whose states to hear every tick once moving: ``reach``, only robots that could come
    within range before their next beacon (``agent.links.robots_to_follow``); ``all``, every
    robot's (N - 1 states a tick, what the swarm sends grows as N^2). Before its first move
    a robot hears everyone."""
    beacon_every_ticks: bounded(1, 1000, "ticks", integer=True) = 10
    """Every this many ticks a robot's state also goes out on its beacon key, which every
    robot hears (1 s at 10 Hz): where the robots one does not follow are."""
    dead_after_s: bounded(0.0, 600.0, "s", low_open=True) = 2.0
    """Liveliness gone and silent this long (wall seconds) -> declared dead, link dropped."""
    t0: bounded(0.0, 1.0e10, "s") = 0.0
    """Epoch second of tick 0 (up to the year 2286)."""
    time_scale: bounded(0.0, 100.0, low_open=True) = 1.0
    stats_every_s: bounded(0.1, 86_400.0, "s") = 10.0
    """Period of the ``stats`` log line (wall seconds)."""
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    cpu_latency_us: bounded(0, MAX_CPU_LATENCY_US, "us", integer=True) | None = None
    """While running, ask the kernel to keep the CPUs out of idle states slower than this to
    leave (Linux PM QoS, ``/dev/cpu_dma_latency``; 0: idle CPUs poll instead of halting).
    Code that runs after a CPU woke runs faster; idle CPUs use more power. None: no request
    (``agent.cpu_latency``)."""
    hal: HalSection = HalSection()
    swarm_params: SwarmParameters
    controller: ControllerParameters
    transport: TransportConfig = TransportConfig()
    trust: TrustConfig = TrustConfig()
    """``[trust]``: this robot's signing key and the fleet roster (``tether keys``), or
    ``insecure = true``; ``tether agent`` refuses to start with neither."""
    obstacles: list[ObstacleDisk] = []

    @model_validator(mode="after")
    def _phase_between_step_start_and_deadline(self) -> "AgentConfig":
        if not -(1.0 - self.gather_fraction) < self.publish_phase < self.gather_fraction:
            raise ValueError(
                f"publish_phase = {self.publish_phase} must lie between -(1 - gather_fraction) = "
                f"{-(1.0 - self.gather_fraction):.3g} (the previous step's start) and "
                f"gather_fraction = {self.gather_fraction:.3g} (the gather deadline)")
        return self

    @property
    def tick_wall_s(self) -> float:
        """Length of one tick in wall seconds."""
        return self.tick_s / self.time_scale

    def controller_settings(self) -> ControllerSettings:
        """The brain's settings."""
        return settings_from_tables(self.controller, self.swarm_params, self.tick_s)

    def obstacle_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Known obstacle centres (M, 2) [m] and radii (M,) [m]."""
        return obstacle_arrays(self.obstacles)

    @property
    def obstacle_sensing_range(self) -> float:
        """Obstacles are perceived within this distance of their surface [m] (inf: all)."""
        return self.swarm_params.obstacle_sensing_range


def parse_agent_config(data: dict[str, Any], source: str = "<robot config>") -> AgentConfig:
    """Validate a parsed TOML mapping; InputError naming ``source`` and the key otherwise."""
    try:
        config = AgentConfig.model_validate(data)
    except ValidationError as error:
        raise InputError(describe_validation_error(source, error)) from None
    _check_backend(config, source)
    return config


def _check_backend(config: AgentConfig, source: str) -> None:
    """The backend is registered and takes the options (its ``options_model``)."""
    from agent.hal.registry import check_hal_options

    # checked with the control tick as command period, as the agent opens it (agent.robot)
    options = {"command_period_s": config.tick_s, **config.hal.options}
    check_hal_options(config.hal.backend, options, source=source,
                      backend_key="hal.backend", options_key=("hal", "options"))


def load_agent_config(path: str | Path) -> AgentConfig:
    """Read and validate a robot config TOML file."""
    path, data = read_toml_file(path, "robot config")
    return parse_agent_config(data, str(path))


def agent_config_from_scenario(
    scenario: "Scenario",
    robot_id: str,
    *,
    swarm: str | None = None,
    t0: float | None = None,
    time_scale: float = 1.0,
    drop: float | None = None,
    connect: tuple[str, ...] = (),
    listen: tuple[str, ...] = (),
    mode: str = "peer",
    multicast_scouting: bool | None = None,
    start_position: tuple[float, float] | None = None,
    start_heading: float | None = None,
    dead_after_s: float | None = None,
    transport_options: Mapping[str, Any] | None = None,
    trust: Mapping[str, Any] | None = None,
    source: str = "<scenario>",
) -> AgentConfig:
    """The config of robot ``robot_id`` of ``scenario``: swarm name = scenario name (unless
    ``swarm``); HAL backend = the robot's ``hal`` (default: the sim backend of the scenario's
    robot model) with its ``hal_options``, starting with its controlled point at the robot's
    position (or ``start_position``); packet loss of the scenario (or ``drop``) as the
    transport's fault layer, seeded per robot. ``t0`` None = 0 (ticks aligned to the epoch).
    ``transport_options``: further ``[transport]`` fields (``config_file``, ``lease_s``, ...)."""
    ids = scenario.ids()
    if robot_id not in ids:
        raise InputError(f"{source}: no robot with id {robot_id!r} (robots: {', '.join(ids)})")
    index = ids.index(robot_id)
    entry = scenario.robots[index]
    if t0 is None:
        t0 = 0.0  # epoch-aligned ticks: agents started apart still agree on tick numbers
    position = entry.position if start_position is None else tuple(start_position)
    heading = entry.heading if start_heading is None else start_heading
    loss = scenario.sim.packet_loss if drop is None else drop
    from agent.hal.registry import backend_for_model, resolve_backend

    backend = getattr(entry, "hal", None) or backend_for_model(scenario.sim.model)
    options: dict[str, Any] = dict(getattr(entry, "hal_options", None) or {})
    options["initial_pose"] = initial_pose_for(backend, position, heading)
    if resolve_backend(backend).point_robot:
        options.setdefault("max_speed_mps", scenario.controller.max_speed)
    explicit = bool(connect or listen)
    scouting = (not explicit) if multicast_scouting is None else multicast_scouting
    data: dict[str, Any] = {
        "id": robot_id,
        "swarm": swarm or scenario.name,
        "tick_s": scenario.sim.dt,
        "t0": t0,
        "time_scale": time_scale,
        "expected_peers": [other for other in ids if other != robot_id],
        # Spread over the tick so the swarm does not wake, send and receive in one burst
        # (default gather deadline 0.4 h: phases from 0 down to -0.48 h).
        "publish_phase": -PUBLISH_SPREAD * (1.0 - AgentConfig.model_fields["gather_fraction"].default) * index / len(ids),
        "hal": {"backend": backend, "options": options},
        "swarm_params": scenario.swarm.parameters().model_dump(),
        "controller": scenario.controller.model_dump(),
        "transport": {
            "mode": mode,
            "connect": tuple(connect),
            "listen": tuple(listen),
            "multicast_scouting": scouting,
            "faults": FaultConfig(drop_probability=loss, seed=scenario.sim.seed * 1000 + index),
            **(transport_options or {}),
        },
        "obstacles": [o.model_dump() for o in scenario.obstacles],
        "trust": dict(trust or {}),
    }
    if dead_after_s is not None:
        data["dead_after_s"] = dead_after_s
    try:
        return parse_agent_config(data, source)
    except InputError:
        raise
    except (ValueError, TypeError) as error:
        raise InputError(f"{source}: {error}") from None
