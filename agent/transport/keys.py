"""Key expressions of tether's wire: every key an agent, the monitor or a tool uses.

    tether/<swarm>/robot/<id>/state    one state per tick (agent.messages.StateMessage)
    tether/<swarm>/robot/<id>/beacon   a copy of every beacon_every_ticks-th state, heard by all
    tether/<swarm>/robot/<id>/truth    ground truth of a simulated robot (TruthMessage)
    tether/<swarm>/robot/<id>/alive    the robot's liveliness token (no payload)
    tether/<swarm>/estop               e-stop and reset of the whole swarm (EstopMessage)
    tether/<swarm>/estop/latch         queryable of every latched node: "latched since, by" (agent.estop)

Swarm names and robot ids are checked to be one safe key chunk each
(:data:`agent.messages.ROBOT_ID_PATTERN`), so no name can widen a subscription (``*``,
``**``) or split a key (``/``). Building keys anywhere else is a bug: everything on the wire
is named here.
"""
from __future__ import annotations

import re
from typing import Literal, get_args

from agent.messages import ROBOT_ID_PATTERN

KEY_PREFIX = "tether"
"""First chunk of every key."""

RobotTopic = Literal["state", "beacon", "truth", "alive"]
"""The last chunk of a per-robot key."""
ROBOT_TOPICS: tuple[str, ...] = get_args(RobotTopic)

_ID_REGEX = re.compile(ROBOT_ID_PATTERN)


def checked_key_chunk(kind: str, value: str) -> str:
    """``value`` if it is a valid swarm name or robot id (``kind`` names which, for the
    error), else ValueError."""
    if not isinstance(value, str) or not _ID_REGEX.match(value):
        raise ValueError(
            f"{kind} {value!r} is not a valid key chunk (1-64 of A-Z a-z 0-9 _ . -, "
            "starting with a letter or digit)"
        )
    return value


def robot_key(swarm: str, robot_id: str, topic: RobotTopic) -> str:
    """``tether/<swarm>/robot/<robot_id>/<topic>``."""
    if topic not in ROBOT_TOPICS:
        raise ValueError(f"topic {topic!r} is not one of {', '.join(ROBOT_TOPICS)}")
    return (f"{KEY_PREFIX}/{checked_key_chunk('swarm', swarm)}/robot/"
            f"{checked_key_chunk('robot id', robot_id)}/{topic}")


def state_key(swarm: str, robot_id: str) -> str:
    """``tether/<swarm>/robot/<robot_id>/state``: one state message per tick."""
    return robot_key(swarm, robot_id, "state")


def alive_key(swarm: str, robot_id: str) -> str:
    """``tether/<swarm>/robot/<robot_id>/alive``: the robot's liveliness token."""
    return robot_key(swarm, robot_id, "alive")


def truth_key(swarm: str, robot_id: str) -> str:
    """``tether/<swarm>/robot/<robot_id>/truth``: ground truth of a simulated robot."""
    return robot_key(swarm, robot_id, "truth")


def beacon_key(swarm: str, robot_id: str) -> str:
    """``tether/<swarm>/robot/<id>/beacon``: a copy of every ``beacon_every_ticks``-th state,
    heard by every robot of the swarm (how a robot learns where far robots are while it
    follows only those within reach on their state keys)."""
    return robot_key(swarm, robot_id, "beacon")


def estop_key(swarm: str) -> str:
    """``tether/<swarm>/estop``: e-stop (latched) and reset of the whole swarm."""
    return f"{KEY_PREFIX}/{checked_key_chunk('swarm', swarm)}/estop"


def estop_latch_key(swarm: str) -> str:
    """``tether/<swarm>/estop/latch``: every latched node answers queries here, so a node
    that starts while its swarm is stopped starts stopped (agent.estop)."""
    return f"{estop_key(swarm)}/latch"


def all_robots_key(swarm: str, topic: RobotTopic) -> str:
    """``tether/<swarm>/robot/*/<topic>``: every robot's key of one topic."""
    if topic not in ROBOT_TOPICS:
        raise ValueError(f"topic {topic!r} is not one of {', '.join(ROBOT_TOPICS)}")
    return f"{KEY_PREFIX}/{checked_key_chunk('swarm', swarm)}/robot/*/{topic}"


def is_robot_id(text: str) -> bool:
    """``text`` is a whole valid robot id (:data:`agent.messages.ROBOT_ID_PATTERN`)."""
    return _ID_REGEX.fullmatch(text) is not None


def robot_id_from_key(key: str, swarm: str, topic: str) -> str | None:
    """The robot id in ``tether/<swarm>/robot/<id>/<topic>``, or None if ``key`` is not of
    that form (or the id is not a valid robot id)."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != KEY_PREFIX or parts[1] != swarm or parts[2] != "robot":
        return None
    if parts[4] != topic or not _ID_REGEX.match(parts[3]):
        return None
    return parts[3]
