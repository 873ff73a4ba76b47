"""One robot's process: open its HAL and its transport, run the agent, release both.

``run_robot`` owns the two resources in one ``ExitStack``: whatever fails (the transport
cannot open, the runtime raises, a signal interrupts start-up), the wheels are stopped, the
Zenoh session is closed and the HAL is released, in that order.
"""
from __future__ import annotations

import logging
import time
from contextlib import ExitStack
from typing import TYPE_CHECKING, Any, Callable

from agent.clock import RobotClock
from agent.config import AgentConfig
from agent.errors import InputError
from agent.logs import log_event
from agent.runtime import AgentRuntime
from agent.transport import Transport

if TYPE_CHECKING:
    from agent.identity import Trust
    from agent.messages import StateDecoder

#: States stamped more than this far ahead of our robot clock [s] are forgeries or broken
#: clocks (robot clocks are NTP/PTP-synchronised).
MAX_CLOCK_LEAD_S = 1.0
#: States older than this [wall s, scaled to robot time] are recordings replayed, not news
#: (a state a few ticks old is already stale; this only keeps old signed states out).
MAX_STATE_AGE_S = 30.0


def robot_clock(config: AgentConfig) -> RobotClock:
    """The robot clock of ``config``: robot time [s], ``time_scale`` times faster than the
    wall clock from ``t0`` (``agent.clock``)."""
    return RobotClock(config.t0, config.time_scale)


def open_robot_hal(config: AgentConfig) -> Any:
    """Open the robot's HAL backend (``agent.hal.registry.open_hal``): its options, the control
    tick as ``command_period_s``, the robot clock for simulated backends, and the speed cap
    of a point robot. InputError for a bad backend or option."""
    from agent.hal.registry import open_hal, resolve_backend

    cls = resolve_backend(config.hal.backend)
    options = dict(config.hal.options)
    if "initial_pose" in options:
        options["initial_pose"] = tuple(options["initial_pose"])
    options.setdefault("command_period_s", config.tick_s)
    if cls.simulated:
        options.setdefault("clock", robot_clock(config))
    if cls.point_robot:
        options.setdefault("max_speed_mps", config.controller.max_speed)
    try:
        return open_hal(config.hal.backend, **options)
    except (TypeError, ValueError) as error:
        raise InputError(f"hal: cannot open backend {config.hal.backend!r}: {error}") from None


def state_decoder(config: AgentConfig, trust: "Trust | None" = None) -> "StateDecoder":
    """The decoder of received states: signatures checked against ``trust``'s roster (None:
    insecure), its jump check in robot time (which runs ``time_scale`` times faster), states
    more than ``MAX_CLOCK_LEAD_S`` ahead of our robot clock or ``MAX_STATE_AGE_S`` behind it
    rejected."""
    from agent.messages import StateDecoder

    return StateDecoder(max_speed_mps=max(2.0, 2.0 * config.controller.max_speed),
                        clock=robot_clock(config), max_clock_lead_s=MAX_CLOCK_LEAD_S, trust=trust,
                        max_age_s=MAX_STATE_AGE_S * config.time_scale)


def robot_trust(config: AgentConfig, logger: logging.Logger | None = None) -> "Trust":
    """The robot's key and roster from ``[trust]`` (InputError if missing or wrong: secure by
    default); logs ``trust`` (what it signs as, what it verifies), or ``insecure`` at ERROR."""
    from agent.identity import load_trust

    trust = load_trust(config.trust, config.id, source="[trust]")
    if logger is not None:
        if trust.secure:
            log_event(logger, logging.INFO, "trust", **trust.describe())
        else:
            log_event(logger, logging.ERROR, "insecure",
                      message="INSECURE: nothing signed, nothing verified: anyone on the network can speak "
                              "for any robot and release an e-stop")
    return trust


def run_robot(config: AgentConfig, logger: logging.Logger, *, max_ticks: int | None = None,
              on_runtime: Callable[[AgentRuntime], None] | None = None) -> None:
    """Open the HAL, then the transport, and run the agent until it stops (``max_ticks``,
    or its ``request_stop``). ``on_runtime`` receives the runtime once both are open (a
    signal handler stops it through that). InputError for a HAL or transport that cannot
    be opened; the HAL is closed in every case."""
    trust = robot_trust(config, logger)  # before the HAL: a missing key is bad input, no motor touched
    with ExitStack() as resources:
        hal = open_robot_hal(config)
        resources.callback(hal.close)
        health = hal.health()
        log_event(logger, logging.INFO if health.ok else logging.ERROR, "hal_open", backend=config.hal.backend,
                  ok=health.ok, reason=health.reason)
        try:
            transport = Transport(config.transport, config.swarm, config.id, clock=time.time,
                                  decoder=state_decoder(config, trust), trust=trust)
            resources.callback(transport.close)
            transport.open()
        except ValueError as error:
            raise InputError(f"transport: {error}") from None
        zenoh = config.transport  # what this agent joined, for whoever reads the log
        log_event(logger, logging.INFO, "zenoh_open", mode=zenoh.mode, connect=list(zenoh.connect),
                  listen=list(zenoh.listen), multicast_scouting=zenoh.multicast_scouting)
        resources.callback(hal.stop)  # last in, first out: the wheels stop before anything closes
        runtime = AgentRuntime(config, transport, hal, logger=logger)
        if on_runtime is not None:
            on_runtime(runtime)
        runtime.run(max_ticks=max_ticks)
