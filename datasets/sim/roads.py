"""Road layout of a scene: the ego's route (straights, curves, intersections) and cross roads.

Traffic drives on the right. A road's centre line is a :class:`Path`; lane ``k`` (0 = next to
the centre line) of the forward direction lies ``(k + 0.5) * lane_width`` to the right of it,
lanes of the backward direction to its left. An optional parking lane runs along each kerb.
All intersections are four-way (or three-way) and right-angled; the route either crosses one
or turns left or right through it on an arc, and the other arms become straight cross roads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ogm_infer.config_dict import DictConfig
from .paths import Path

PARKING_LANE_M = 2.2


@dataclass(frozen=True)
class RoadConfig(DictConfig):
    """Knobs of the route generator. Lengths in metres, angles in degrees."""

    lane_width: float = 3.5
    straight_min: float = 30.0
    straight_max: float = 120.0
    curve_radius_min: float = 40.0
    curve_radius_max: float = 220.0
    curve_angle_min: float = 15.0
    curve_angle_max: float = 80.0
    turn_radius_min: float = 9.0
    turn_radius_max: float = 14.0
    cross_road_length: float = 110.0
    p_intersection: float = 0.4
    p_curve: float = 0.3
    p_turn_at_intersection: float = 0.6
    p_two_lanes: float = 0.5
    p_parking: float = 0.4

    def __post_init__(self) -> None:
        if not self.lane_width > 0:
            raise ValueError(f"RoadConfig.lane_width must be positive, got {self.lane_width}")
        if not 0 < self.straight_min <= self.straight_max:
            raise ValueError("RoadConfig needs 0 < straight_min <= straight_max")
        if not 0 < self.curve_radius_min <= self.curve_radius_max:
            raise ValueError("RoadConfig needs 0 < curve_radius_min <= curve_radius_max")
        if not self.turn_radius_min > 2 * self.lane_width:
            raise ValueError("RoadConfig.turn_radius_min must exceed two lane widths so that "
                             "the inner lane of a turn keeps a positive radius")
        for name in ("p_intersection", "p_curve", "p_turn_at_intersection", "p_two_lanes",
                     "p_parking"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"RoadConfig.{name} must be a probability, got {getattr(self, name)}")
        if self.p_intersection + self.p_curve > 1.0:
            raise ValueError("RoadConfig.p_intersection + p_curve must not exceed 1")


@dataclass(frozen=True, eq=False)
class Road:
    center: Path
    lanes: int              # per direction
    lane_width: float
    parking: bool

    @property
    def carriageway_half_width(self) -> float:
        """Centre line to the outer edge of the driving lanes."""
        return self.lanes * self.lane_width

    @property
    def half_width(self) -> float:
        """Centre line to the kerb."""
        return self.carriageway_half_width + (PARKING_LANE_M if self.parking else 0.0)

    def lane_offset(self, k: int) -> float:
        """Lateral offset (to the right, metres) of lane ``k``'s centre in its direction."""
        return (k + 0.5) * self.lane_width

    def lane_path(self, k: int, forward: bool = True) -> Path:
        base = self.center if forward else self.center.reversed()
        return base.offset(-self.lane_offset(k))


@dataclass(frozen=True)
class Intersection:
    """A right-angled intersection on the route: ``arms`` are the headings (radians) of the roads
    leaving the centre; ``s_route`` is the route's arc length at the point nearest the centre;
    ``s_enter`` where the route enters it (its turn's arc, or the crossing, begins);
    ``turn`` is -1 (right), 0 (straight) or +1 (left) for the route."""

    x: float
    y: float
    arms: tuple[float, ...]
    s_route: float
    s_enter: float
    turn: int


@dataclass(frozen=True, eq=False)
class RoadNetwork:
    route: Road
    cross_roads: tuple[Road, ...]
    intersections: tuple[Intersection, ...]

    @property
    def roads(self) -> tuple[Road, ...]:
        return (self.route,) + self.cross_roads

    def clearance(self, points: np.ndarray, include_parking: bool = True) -> np.ndarray:
        """For each point ``(N, 2)``, its distance to the nearest road surface edge: negative
        inside a road (its carriageway, and its parking lanes if ``include_parking``)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(points), np.inf)
        for road in self.roads:
            half = road.half_width if include_parking else road.carriageway_half_width
            out = np.minimum(out, road.center.distance_to(points) - half)
        return out


def build_network(rng: np.random.Generator, cfg: RoadConfig, min_length: float,
                  max_tries: int = 50) -> RoadNetwork:
    """A route at least ``min_length`` long that does not run back into itself, with the cross
    roads of its intersections."""
    for _ in range(max_tries):
        net = _try_network(rng, cfg, min_length)
        if net is not None:
            return net
    raise RuntimeError(f"no non-self-intersecting route of {min_length:.0f} m in {max_tries} tries")


def _try_network(rng: np.random.Generator, cfg: RoadConfig, min_length: float) -> RoadNetwork | None:
    lanes = 2 if rng.random() < cfg.p_two_lanes else 1
    parking = bool(rng.random() < cfg.p_parking)
    heading0 = float(rng.uniform(-math.pi, math.pi))
    # The route starts well behind the ego's start so that structure and traffic behind it exist.
    pieces: list[tuple[float, float]] = []
    crossings: list[tuple[float, float, int, float]] = []   # (s entering, heading in, turn, r)
    total, heading = 0.0, heading0
    pieces.append((float(rng.uniform(cfg.straight_min, cfg.straight_max)) + 60.0, 0.0))
    total += pieces[-1][0]
    while total < min_length:
        u = rng.random()
        if u < cfg.p_intersection:
            approach = float(rng.uniform(25.0, 45.0))
            pieces.append((approach, 0.0))
            total += approach
            r = float(rng.uniform(cfg.turn_radius_min, cfg.turn_radius_max))
            if rng.random() < cfg.p_turn_at_intersection:
                # Lean against the heading accumulated so far: routes that keep turning one way
                # run into themselves.
                p_left = 0.3 if heading - heading0 > 0.5 else 0.7 if heading - heading0 < -0.5 else 0.5
                turn = 1 if rng.random() < p_left else -1
                pieces.append((r * math.pi / 2.0, turn / r))
                crossings.append((total, heading, turn, r))
                heading += turn * math.pi / 2.0
                total += r * math.pi / 2.0
            else:
                pieces.append((2.0 * r, 0.0))
                crossings.append((total, heading, 0, r))
                total += 2.0 * r
            exit_len = float(rng.uniform(25.0, 45.0))
            pieces.append((exit_len, 0.0))
            total += exit_len
        elif u < cfg.p_intersection + cfg.p_curve:
            angle = math.radians(float(rng.uniform(cfg.curve_angle_min, cfg.curve_angle_max)))
            radius = float(rng.uniform(cfg.curve_radius_min, cfg.curve_radius_max))
            p_left = 0.3 if heading - heading0 > 0.5 else 0.7 if heading - heading0 < -0.5 else 0.5
            sign = 1 if rng.random() < p_left else -1
            pieces.append((radius * angle, sign / radius))
            heading += sign * angle
            total += radius * angle
        else:
            length = float(rng.uniform(cfg.straight_min, cfg.straight_max))
            pieces.append((length, 0.0))
            total += length
    pieces.append((150.0, 0.0))   # run-out beyond the farthest point the lidar can see
    center = Path.from_pieces(0.0, 0.0, heading0, pieces)
    if _self_intersects(center, clearance=30.0):
        return None
    route = Road(center, lanes, cfg.lane_width, parking)

    cross_roads, intersections = [], []
    for s_start, h_in, turn, r in crossings:
        # The centre is where the incoming and outgoing centre lines meet: r ahead of the point
        # where the turn's arc (or the crossing's straight) begins.
        sx, sy, _ = center.at(s_start)
        cx, cy = float(sx) + r * math.cos(h_in), float(sy) + r * math.sin(h_in)
        s_c = s_start + (r * math.pi / 4.0 if turn else r)
        h_out = h_in + turn * math.pi / 2.0
        used = {_angle_key(h_in + math.pi), _angle_key(h_out)}
        arms = [h_in + math.pi, h_out]
        candidates = [h_in, h_in + math.pi / 2.0, h_in - math.pi / 2.0]
        free = [h for h in candidates if _angle_key(h) not in used]
        if rng.random() < 0.25 and len(free) > 1:
            free = free[:1] if rng.random() < 0.5 else free[1:]   # a T-junction
        for h in free:
            arm = Path.from_pieces(cx, cy, h, [(cfg.cross_road_length, 0.0)])
            cross_roads.append(Road(arm, lanes, cfg.lane_width, parking))
            arms.append(h)
        intersections.append(Intersection(cx, cy, tuple(float(a) for a in arms), float(s_c),
                                          float(s_start), turn))
    return RoadNetwork(route, tuple(cross_roads), tuple(intersections))


def _angle_key(a: float) -> int:
    return int(round(((a + math.pi) % (2 * math.pi)) / (math.pi / 2.0))) % 4


def _self_intersects(path: Path, clearance: float) -> bool:
    """True when two parts of ``path`` more than ``3 * clearance`` apart along it come closer
    than ``clearance``."""
    step = max(1, int(2.0 / max(path.s[1] - path.s[0], 1e-6)))
    xy, s = path.xy[::step], path.s[::step]
    for i in range(0, len(xy), 512):
        d2 = ((xy[i:i + 512, None, :] - xy[None, :, :]) ** 2).sum(-1)
        far_along = np.abs(s[i:i + 512, None] - s[None, :]) > 3.0 * clearance
        if np.any(d2[far_along] < clearance ** 2):
            return True
    return False
