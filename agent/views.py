"""What robots know at one tick, stacked for a batch of deciding robots.

The control law, the guard and the brain take a ``LocalViews``: N deciding robots with their
own positions, and edge lists that say which neighbour or obstacle belongs to which robot.
The simulator passes all N robots at once; an agent passes a batch of one, built from its
neighbours' states by ``views_from_states`` (through ``single_robot_views``). Both therefore
run the same vectorised code (``np.bincount`` sums over edges, no per-robot Python loops).

Units: metres, seconds, radians. Shapes: N robots, E directed links, M obstacle sightings,
B nearby bodies.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Protocol

import numpy as np


def _empty_points() -> np.ndarray:
    return np.zeros((0, 2))


def _empty_indices() -> np.ndarray:
    return np.zeros(0, dtype=np.intp)


@dataclass(frozen=True)
class LocalViews:
    """Each deciding robot's knowledge at tick k.

    Attributes:
        position: (N, 2) own positions q_i [m].
        link_owner: (E,) index of the deciding robot that owns each directed link i -> j.
        link_position: (E, 2) the neighbour's position q_j as last received by its owner [m].
        link_age_ticks: (E,) how many ticks old that state is (0 = this tick's state).
        link_confirmed: (E,) the neighbour's own state lists the owner as a link (handshake).
        obstacle_owner: (M,) index of the robot that perceives each obstacle.
        obstacle_center: (M, 2) obstacle centres q_o [m].
        obstacle_radius: (M,) obstacle radii rho_o [m].
        body_owner: (B,) index of the robot near which another body is.
        body_position: (B, 2) that other robot's position as last received [m].
        body_age_ticks: (B,) age of that state in ticks.
        velocity: (N, 2) each deciding robot's velocity command of the step in progress [m/s]
            (None: at rest). The guard limits how much the next command may differ from it.
        link_velocity: (E, 2) the velocity the neighbour's state said (the command of its
            step in progress) [m/s]; None: unknown (the guard assumes the worst).
        body_velocity: (B, 2) likewise for the other bodies [m/s].
    """

    position: np.ndarray
    link_owner: np.ndarray = field(default_factory=_empty_indices)
    link_position: np.ndarray = field(default_factory=_empty_points)
    link_age_ticks: np.ndarray | None = None
    link_confirmed: np.ndarray | None = None
    obstacle_owner: np.ndarray = field(default_factory=_empty_indices)
    obstacle_center: np.ndarray = field(default_factory=_empty_points)
    obstacle_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    body_owner: np.ndarray = field(default_factory=_empty_indices)
    body_position: np.ndarray = field(default_factory=_empty_points)
    body_age_ticks: np.ndarray | None = None
    velocity: np.ndarray | None = None
    link_velocity: np.ndarray | None = None
    body_velocity: np.ndarray | None = None

    @property
    def robot_count(self) -> int:
        return int(self.position.shape[0])

    def ages(self) -> np.ndarray:
        """(E,) link state ages in ticks (zeros when not given)."""
        if self.link_age_ticks is None:
            return np.zeros(self.link_owner.shape[0], dtype=np.int64)
        return self.link_age_ticks

    def own_velocity(self) -> np.ndarray:
        """(N, 2) the deciding robots' commands of the step in progress [m/s] (zeros when
        not given: at rest)."""
        if self.velocity is None:
            return np.zeros((self.robot_count, 2))
        return self.velocity

    def own_speed(self) -> np.ndarray:
        """(N,) the deciding robots' speeds |own_velocity()| [m/s] (``norm_rows``), computed once
        per views and kept with the velocity array they were computed for (so views made from
        these by ``replaced`` with another velocity compute theirs); read only. The guard reads
        them in five places a tick."""
        cached = self.__dict__.get("_own_speed")
        if cached is None or cached[0] is not self.velocity or cached[1] != self.robot_count:
            speed = norm_rows(self.own_velocity())
            speed.flags.writeable = False
            cached = (self.velocity, self.robot_count, speed)
            self.__dict__["_own_speed"] = cached
        return cached[2]

    def confirmed(self) -> np.ndarray:
        """(E,) handshake flags (all True when not given)."""
        if self.link_confirmed is None:
            return np.ones(self.link_owner.shape[0], dtype=bool)
        return self.link_confirmed

    def link_groups(self, compute: bool = True) -> OwnerGroups | None:
        """``owner_groups(link_owner, robot_count)``, computed once per views (kept with the
        ``link_owner`` array it was computed for, so views made from these by ``replaced``
        with other links compute their own). ``compute`` False: None unless computed already."""
        cached = self.__dict__.get("_link_groups")
        if cached is None or cached[0] is not self.link_owner or cached[1] != self.robot_count:
            if not compute:
                return None
            cached = (self.link_owner, self.robot_count, owner_groups(self.link_owner, self.robot_count))
            self.__dict__["_link_groups"] = cached
        return cached[2]

    def with_link_starts(self, starts: np.ndarray) -> "LocalViews":
        """These views, their link groups taken from ``starts`` (N + 1,) int64 (robot i's links
        are rows starts[i]:starts[i + 1]; what ``np.searchsorted(link_owner, arange(N + 1))``
        gives for owner-sorted links, as a simulator that keeps its edges sorted knows it)
        instead of checked and searched for; the same groups ``link_groups`` computes."""
        groups = owner_groups(self.link_owner, self.robot_count, starts)
        self.__dict__["_link_groups"] = (self.link_owner, self.robot_count, groups)
        return self

    def with_link_rows(self, rows: np.ndarray, with_groups: bool = True,
                       owners_and_positions_only: bool = False) -> "LocalViews":
        """These views with only the links ``rows`` (sorted, distinct) of the link arrays; the
        link groups, if computed here, are carried over (``OwnerGroups.of_rows``) unless
        ``with_groups`` is False (a caller that sums nothing over the links).
        ``owners_and_positions_only``: the links' ages, handshake flags and velocities are left
        out (None: fresh, confirmed, unknown), for a caller that reads only where the
        neighbours are (the fast law's potential; their copies cost ~25 us at 12 000 links)."""
        def pick(values: np.ndarray | None) -> np.ndarray | None:
            return None if values is None or owners_and_positions_only else gather_rows(values, rows)

        owner = gather_rows(self.link_owner, rows)
        views = replaced(self, link_owner=owner, link_position=gather_rows(self.link_position, rows),
                         link_age_ticks=pick(self.link_age_ticks), link_confirmed=pick(self.link_confirmed),
                         link_velocity=pick(self.link_velocity))
        groups = self.link_groups(compute=False) if with_groups else None
        if groups is not None:
            views.__dict__["_link_groups"] = (owner, self.robot_count, groups.of_rows(rows))
        return views


#: From this many edges, per-robot sums over edges sorted by owner run as scipy's compiled
#: CSR matrix-vector product (``OwnerGroups``); below it (an agent: one robot and its
#: neighbours, which never loads scipy) and for unsorted owners, ``np.bincount``.
GROUPED_SUM_EDGES = 512


@dataclass(frozen=True)
class OwnerGroups:
    """Edges sorted by owner as the rows of a sparse matrix: robot i's edges are
    ``starts[i]:starts[i + 1]`` (``starts`` (N + 1,)), ``columns`` (E,) = 0..E-1, ``ones`` (E,).
    ``sum(values)``: per-robot sums of ``values`` (E,), each row summed from 0.0 in edge order
    (``csr_matvec``: sum += values[e] * 1.0), the additions ``np.bincount`` makes, in the same
    order, bit for bit, about three times as fast at the simulator's sizes."""

    starts: np.ndarray
    columns: np.ndarray
    ones: np.ndarray

    def rows_of(self, robots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For sorted distinct ``robots`` (K,): the rows of their edges in order and each
        row's robot numbered 0..K-1 as in ``robots`` (what a renumbering of the owners and
        a nonzero over every edge give)."""
        first = take_rows(self.starts, robots)
        count = take_rows(self.starts, robots + 1) - first
        before = np.cumsum(count) - count  # edges of the robots before each
        total = int(before[-1] + count[-1]) if robots.shape[0] else 0
        rows = np.repeat(first - before, count) + np.arange(total)
        return rows, np.repeat(np.arange(robots.shape[0]), count)

    def of_rows(self, rows: np.ndarray) -> "OwnerGroups | None":
        """The groups of the edges ``rows`` (sorted, distinct) alone, renumbered 0..K-1: what
        ``owner_groups`` of their owners gives (robot i keeps the rows before ``starts[i]``
        that are kept before it), without checking the owners again."""
        edges = rows.shape[0]
        if edges < GROUPED_SUM_EDGES:
            return None
        starts = np.searchsorted(rows, self.starts).astype(np.int64, copy=False)
        return OwnerGroups(starts=starts, columns=_COLUMNS[:edges], ones=_ONES[:edges])

    def sum(self, values: np.ndarray) -> np.ndarray:
        result = np.zeros(self.starts.shape[0] - 1)
        _csr_matvec(result.shape[0], self.columns.shape[0], self.starts, self.columns,
                    np.ascontiguousarray(values, dtype=np.float64), self.ones, result)
        return result


_csr_matvec = None


def owner_groups(owner: np.ndarray, robot_count: int, starts: np.ndarray | None = None) -> OwnerGroups | None:
    """``OwnerGroups`` of ``owner`` (E,) when it has at least GROUPED_SUM_EDGES edges, is
    sorted and in 0..robot_count-1 (and scipy is there); else None (``np.bincount``).
    ``starts``: the groups' starts (N + 1,) int64 when the caller knows them (``owner``
    sorted and in range: not checked)."""
    global _csr_matvec
    if owner.shape[0] < GROUPED_SUM_EDGES:
        return None
    if starts is None and (owner[0] < 0 or owner[-1] >= robot_count or not bool((owner[1:] >= owner[:-1]).all())):
        return None
    if _csr_matvec is None:
        try:
            from scipy.sparse._sparsetools import csr_matvec  # the loop behind csr_array @ vector
        except ImportError:  # pragma: no cover - scipy is a simulator dependency
            return None
        _csr_matvec = csr_matvec
    global _COLUMNS, _ONES
    edges = owner.shape[0]
    if _COLUMNS.shape[0] < edges:  # kept from call to call (read only), grown as needed
        _COLUMNS, _ONES = np.arange(2 * edges, dtype=np.int64), np.ones(2 * edges)
        _COLUMNS.flags.writeable = _ONES.flags.writeable = False
    if starts is None:
        starts = np.searchsorted(owner, np.arange(robot_count + 1)).astype(np.int64, copy=False)
    return OwnerGroups(starts=starts, columns=_COLUMNS[:edges], ones=_ONES[:edges])


_COLUMNS, _ONES = np.zeros(0, dtype=np.int64), np.zeros(0)


def replaced(obj, **changes):  # noqa: ANN001, ANN201 - any dataclass instance
    """``dataclasses.replace(obj, **changes)``: a new instance with those fields changed.
    For a dataclass whose fields are all ``__init__`` fields and that has no
    ``__post_init__`` (the views, the simulator's state), the other fields are copied over
    without running ``__init__`` again (a replace of a 20-field state costs ~5 us, this
    ~1 us); any other object goes through ``dataclasses.replace``."""
    names = _plain_fields(type(obj))
    if names is None or not names.issuperset(changes):
        return replace(obj, **changes)
    new = object.__new__(type(obj))
    new.__dict__.update(obj.__dict__)
    new.__dict__.update(changes)
    return new


_PLAIN_FIELDS: dict[type, frozenset[str] | None] = {}


def _plain_fields(cls: type) -> frozenset[str] | None:
    """The field names of a dataclass ``replaced`` may copy directly, else None."""
    if cls not in _PLAIN_FIELDS:
        plain = hasattr(cls, "__dataclass_fields__") and not hasattr(cls, "__post_init__") \
            and not hasattr(cls, "__slots__") and all(f.init for f in fields(cls))
        _PLAIN_FIELDS[cls] = frozenset(f.name for f in fields(cls)) if plain else None
    return _PLAIN_FIELDS[cls]


# Row-wise helpers for (E,) and (E, 2) edge arrays. Each gives exactly the values of the plain
# numpy expression in its docstring (the same floating-point operations in the same order);
# they exist because numpy's fancy indexing, broadcasting against a column and row-wise
# ``where`` on (E, 2) arrays cost 3-10 times as much as these forms at the simulator's sizes.


def take_rows(values: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``values[index]`` for an integer ``index`` array: rows of an (N,) or (N, d) array."""
    return values.take(index, axis=0)


def gather_rows(values: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``take_rows(values, index)`` for an integer ``index`` the code built itself, every entry
    in -len..len-1 (owners, neighbours, the pair table's columns, kept rows): numpy's ``wrap``
    mode, which for such an index gives the very rows of the default (``raise``) mode without
    its per-entry check that may raise (on thousands of rows about 20 % less time). An entry
    out of range would wrap round instead of raising: not for indices from outside."""
    return values.take(index, axis=0, mode="wrap")


def where_rows(mask: np.ndarray, chosen: np.ndarray | float, other: np.ndarray | float) -> np.ndarray:
    """``np.where(mask[:, None], chosen, other)``: (E, 2) rows of ``chosen`` where ``mask``
    (E,), else of ``other``; each an (E, 2) array or a scalar."""
    first, second = _as_items(chosen), _as_items(other)
    if first is not None and second is not None and not (np.ndim(first) == 0 and np.ndim(second) == 0):
        # one 16-byte item per row: a plain 1-D select
        return np.where(mask, first, second).view(np.float64).reshape(-1, 2)
    return np.where(np.asarray(mask)[:, None], chosen, other)


def put_rows(target: np.ndarray, index: np.ndarray, rows: np.ndarray) -> None:
    """``target[index] = rows`` in place, for an integer ``index`` (K,) into the rows of
    ``target`` (E,) or (E, 2) and ``rows`` (K,) or (K, 2) (a C-contiguous float (E, 2) pair
    of arrays is written as 16-byte items: 2-D fancy assignment costs about five times as much)."""
    first, second = _as_items(target), _as_items(rows)
    if isinstance(first, np.ndarray) and isinstance(second, np.ndarray):
        first[index] = second
    else:
        target[index] = rows


def _as_items(rows: np.ndarray | float) -> np.ndarray | complex | None:
    """A C-contiguous float (E, 2) array as (E,) complex items (a view), a float scalar as the
    item (value, value); None for anything else."""
    if isinstance(rows, np.ndarray):
        if rows.dtype == np.float64 and rows.ndim == 2 and rows.shape[1] == 2 and rows.flags.c_contiguous:
            return rows.view(np.complex128)[:, 0]
        return None
    if isinstance(rows, float):
        return complex(rows, rows)
    return None


def scale_rows(factor: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """``factor[:, None] * vectors``: each row of ``vectors`` (E, 2) times ``factor`` (E,)."""
    result = np.empty((factor.shape[0], 2))
    np.multiply(factor, vectors[:, 0], out=result[:, 0])
    np.multiply(factor, vectors[:, 1], out=result[:, 1])
    return result


def divide_rows(vectors: np.ndarray, divisor: np.ndarray) -> np.ndarray:
    """``vectors / divisor[:, None]``: each row of ``vectors`` (E, 2) divided by ``divisor`` (E,)."""
    result = np.empty((divisor.shape[0], 2))
    np.divide(vectors[:, 0], divisor, out=result[:, 0])
    np.divide(vectors[:, 1], divisor, out=result[:, 1])
    return result


def dot_rows(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """``np.einsum("ij,ij->i", first, second)`` for (E, 2) arrays: row-wise dot products
    (einsum sums into a zero, so a product sum of -0 is +0: the trailing + 0.0)."""
    products = first * second
    result = products[:, 0] + products[:, 1]
    result += 0.0
    return result


def squared_norm_rows(vectors: np.ndarray) -> np.ndarray:
    """``dot_rows(vectors, vectors)``: squared row lengths of an (E, 2) array (a sum of two
    squares is never -0, so einsum's zero start changes nothing here)."""
    squares = vectors * vectors
    return squares[:, 0] + squares[:, 1]


def norm_rows(vectors: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(vectors, axis=1)`` for an (E, 2) array: row lengths (the squares of
    both columns in one multiplication, then their sum and its root in place: one numpy call
    fewer than squaring column by column)."""
    squares = vectors * vectors
    length = squares[:, 0] + squares[:, 1]
    return np.sqrt(length, out=length) if length.dtype == np.float64 else np.sqrt(length)


def segment_sum(owner: np.ndarray, values: np.ndarray, robot_count: int,
                groups: OwnerGroups | None = None) -> np.ndarray:
    """Sum per-edge ``values`` (E,) or (E, d) into per-robot totals (N,) or (N, d)
    (``np.bincount``; ``groups``: ``owner_groups(owner, robot_count)``, the same sums faster)."""
    add = _adder(owner, robot_count, groups)
    if values.ndim == 1:
        return add(values)
    result = np.empty((robot_count, values.shape[1]))
    for c in range(values.shape[1]):
        result[:, c] = add(values[:, c])
    return result


def segment_sum_scaled(owner: np.ndarray, factor: np.ndarray, vectors: np.ndarray, robot_count: int,
                       groups: OwnerGroups | None = None) -> np.ndarray:
    """``segment_sum(owner, factor[:, None] * vectors, robot_count)`` for (E, 2) ``vectors``
    and (E,) ``factor``, without the (E, 2) product: (N, 2) per-robot totals."""
    add = _adder(owner, robot_count, groups)
    result = np.empty((robot_count, 2))
    result[:, 0] = add(factor * vectors[:, 0])
    result[:, 1] = add(factor * vectors[:, 1])
    return result


def _adder(owner: np.ndarray, robot_count: int, groups: OwnerGroups | None):  # noqa: ANN202
    """values (E,) -> per-robot sums (N,): ``groups.sum`` or ``np.bincount``."""
    if groups is not None:
        return groups.sum
    return lambda values: np.bincount(owner, weights=values, minlength=robot_count)


def segment_min(owner: np.ndarray, values: np.ndarray, robot_count: int, initial: float) -> np.ndarray:
    """Per-robot minimum of per-edge ``values`` (E,); ``initial`` where a robot has no edge."""
    result = np.full(robot_count, initial, dtype=float)
    np.minimum.at(result, owner, values)
    return result


def single_robot_views(
    position: np.ndarray,
    neighbour_positions: np.ndarray,
    obstacle_centers: np.ndarray | None = None,
    obstacle_radii: np.ndarray | None = None,
    *,
    neighbour_age_ticks: np.ndarray | None = None,
    neighbour_confirmed: np.ndarray | None = None,
    body_positions: np.ndarray | None = None,
    body_age_ticks: np.ndarray | None = None,
    velocity: np.ndarray | None = None,
    neighbour_velocities: np.ndarray | None = None,
    body_velocities: np.ndarray | None = None,
) -> LocalViews:
    """Views for one robot (a batch of one): what an agent builds every tick.

    ``position`` (2,) q_i [m]; ``neighbour_positions`` (E, 2) its linked neighbours q_j [m],
    with their state ages [ticks] and handshake flags (None: fresh and confirmed);
    obstacles (M, 2) centres and (M,) radii [m]; other bodies (B, 2) [m] with their ages;
    ``velocity`` (2,) its command of the step in progress [m/s] (None: at rest) and the
    velocities the neighbours' and bodies' states said [m/s] (None: unknown)."""
    neighbour_positions = np.asarray(neighbour_positions, dtype=float).reshape(-1, 2)
    centers = np.zeros((0, 2)) if obstacle_centers is None else np.asarray(obstacle_centers, float).reshape(-1, 2)
    radii = np.zeros(0) if obstacle_radii is None else np.asarray(obstacle_radii, float).reshape(-1)
    bodies = np.zeros((0, 2)) if body_positions is None else np.asarray(body_positions, float).reshape(-1, 2)
    return LocalViews(
        position=np.asarray(position, dtype=float).reshape(1, 2),
        link_owner=np.zeros(neighbour_positions.shape[0], dtype=np.intp),
        link_position=neighbour_positions,
        link_age_ticks=neighbour_age_ticks,
        link_confirmed=neighbour_confirmed,
        obstacle_owner=np.zeros(centers.shape[0], dtype=np.intp),
        obstacle_center=centers,
        obstacle_radius=radii,
        body_owner=np.zeros(bodies.shape[0], dtype=np.intp),
        body_position=bodies,
        body_age_ticks=body_age_ticks,
        velocity=None if velocity is None else np.asarray(velocity, dtype=float).reshape(1, 2),
        link_velocity=None if neighbour_velocities is None
        else np.asarray(neighbour_velocities, dtype=float).reshape(-1, 2),
        body_velocity=None if body_velocities is None else np.asarray(body_velocities, dtype=float).reshape(-1, 2),
    )


class StateLike(Protocol):
    """What views need of a neighbour's state (``agent.messages.StateMessage``)."""

    pos: tuple[float, float]
    vel: tuple[float, float]
    links: tuple[str, ...]


def views_from_states(
    position: np.ndarray,
    robot_id: str,
    links: Iterable[str],
    states: Mapping[str, StateLike],
    ages: Mapping[str, int],
    obstacle_centers: np.ndarray,
    obstacle_radii: np.ndarray,
    with_bodies: bool,
    velocity: np.ndarray | None = None,
) -> LocalViews:
    """One agent's views at a tick, from the neighbours' latest usable ``states``.

    :param position: (2,) this robot's q_i [m].
    :param robot_id: this robot's id (a neighbour whose state lists it confirms the link).
    :param links: its linked neighbours (each must have a state).
    :param states: robot id -> its latest usable state.
    :param ages: robot id -> that state's age [ticks].
    :param obstacle_centers: (M, 2) obstacles it knows or senses [m], radii (M,) [m].
    :param with_bodies: every robot with a state is also a body near it (robots with a body
        radius, for the guard); otherwise none is.
    :param velocity: (2,) this robot's command of the step in progress [m/s] (None: at rest);
        the neighbours' come from their states' ``vel``.
    """
    linked = sorted(links)
    body_ids = sorted(states) if with_bodies else []
    return single_robot_views(
        position,
        np.array([states[j].pos for j in linked], dtype=float).reshape(-1, 2),
        obstacle_centers,
        obstacle_radii,
        neighbour_age_ticks=np.array([ages[j] for j in linked], dtype=np.int64),
        neighbour_confirmed=np.array([robot_id in states[j].links for j in linked], dtype=bool),
        body_positions=np.array([states[j].pos for j in body_ids], dtype=float).reshape(-1, 2),
        body_age_ticks=np.array([ages[j] for j in body_ids], dtype=np.int64),
        velocity=velocity,
        neighbour_velocities=np.array([states[j].vel for j in linked], dtype=float).reshape(-1, 2),
        body_velocities=np.array([states[j].vel for j in body_ids], dtype=float).reshape(-1, 2),
    )


def obstacles_in_range(
    position: np.ndarray,
    centers: np.ndarray,
    radii: np.ndarray,
    sensed: Sequence[tuple[tuple[float, float], float]],
    sensing_range_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The obstacles a robot at ``position`` [m] considers: the known ones (``centers``
    (M, 2), ``radii`` (M,) [m]) and the ``sensed`` ones (``[((x, y), r)]``, odometry frame),
    those whose surface is nearer than ``sensing_range_m`` (all of them if it is infinite)."""
    if sensed:
        centers = np.concatenate([centers, np.array([c for c, _ in sensed], dtype=float).reshape(-1, 2)])
        radii = np.concatenate([radii, np.array([r for _, r in sensed], dtype=float)])
    if radii.size and math.isfinite(sensing_range_m):
        surface = np.linalg.norm(centers - position, axis=1) - radii
        keep = surface < sensing_range_m
        centers, radii = centers[keep], radii[keep]
    return centers, radii
