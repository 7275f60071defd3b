"""Traffic: cars, vans, buses, cyclists and pedestrians with plausible kinematics.

Every agent follows a path (a lane, a turn through an intersection, a pavement, a zebra
crossing) with the shared longitudinal model (:mod:`ogm_datasets.sim.longitudinal`): cruising,
braking for curves, stopping and pulling away. Overtakers change lanes around the ego. Agents
enter the scene at the start of their path and leave it at the end; parked cars stand still.

Agents never overlap: each candidate is checked against the ego, the agents accepted before
it and the static structure at every frame, and dropped on contact (footprints are covered by
a few circles). Only agents that come within ``relevant_range`` of the ego are kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ogm_infer.config_dict import DictConfig
from .ego import KMH, EgoTrack
from .longitudinal import Stop, integrate, speed_cap
from .paths import Path
from .primitives import MATERIAL_PERSON, MATERIAL_VEHICLE, BoxSet, CylinderSet
from .roads import Intersection, Road, RoadNetwork
from .scene import StaticScene
from .terrain import Terrain


@dataclass(frozen=True)
class AgentType:
    label: str                                  # KITTI objectType
    length: tuple[float, float]
    width: tuple[float, float]
    height: tuple[float, float]
    speed_kmh: tuple[float, float]
    accel: float
    decel: float


# KITTI has no bus class; its raw tracklets put large road vehicles under Truck.
TYPES = {
    "car": AgentType("Car", (3.8, 4.9), (1.6, 1.9), (1.4, 1.65), (25.0, 60.0), 2.0, 2.5),
    "van": AgentType("Van", (4.8, 6.0), (1.9, 2.1), (1.9, 2.5), (25.0, 50.0), 1.5, 2.2),
    "bus": AgentType("Truck", (10.0, 12.5), (2.45, 2.55), (2.9, 3.3), (20.0, 45.0), 1.0, 1.8),
    "cyclist": AgentType("Cyclist", (1.6, 1.9), (0.5, 0.7), (1.6, 1.85), (10.0, 24.0), 1.0, 2.0),
    "pedestrian": AgentType("Pedestrian", (0.5, 0.8), (0.5, 0.7), (1.5, 1.9), (3.0, 6.0), 0.8, 1.5),
}


@dataclass(frozen=True)
class TrafficConfig(DictConfig):
    """Expected numbers of agents of each kind that come near the ego, per 100 m of road it
    drives or sees ahead (cross traffic: per intersection); each drive scales them all by a
    density drawn from ``density_min .. density_max``."""

    oncoming: float = 3.0
    same_direction: float = 1.5
    overtakers: float = 0.4
    # Same-direction traffic in the ego's neighbour lane at about its speed: on the real sample
    # a car keeps pace a lane to the side for the whole drive, and the cells that change most
    # between its grids are that car's.
    alongside: float = 0.5
    cross_per_intersection: float = 3.0
    cyclists: float = 1.0
    walkers: float = 5.0
    crossers: float = 1.0
    density_min: float = 0.2
    density_max: float = 1.0
    p_van: float = 0.15
    p_bus: float = 0.06
    relevant_range: float = 80.0
    lateral_accel: float = 2.2

    def __post_init__(self) -> None:
        for name in ("oncoming", "same_direction", "overtakers", "alongside", "cross_per_intersection",
                     "cyclists", "walkers", "crossers", "density_min"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrafficConfig.{name} must be non-negative, got {getattr(self, name)}")
        if self.density_max < self.density_min:
            raise ValueError("TrafficConfig needs density_min <= density_max")
        if not (0 <= self.p_van and 0 <= self.p_bus and self.p_van + self.p_bus <= 1):
            raise ValueError("TrafficConfig.p_van and p_bus must be probabilities summing to <= 1")
        if not self.relevant_range > 0 or not self.lateral_accel > 0:
            raise ValueError("TrafficConfig.relevant_range and lateral_accel must be positive")


@dataclass(frozen=True, eq=False)
class Agent:
    """One agent over the drive's frames: footprint centre ``x, y`` and heading ``yaw`` (world),
    ``present`` where it is in the scene."""

    kind: str
    length: float
    width: float
    height: float
    reflectance: float
    present: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray

    @property
    def label(self) -> str:
        return TYPES[self.kind].label

    @property
    def moving(self) -> bool:
        p = self.present
        return bool(p.any() and np.hypot(np.ptp(self.x[p]), np.ptp(self.y[p])) > 0.5)

    def pose_at(self, frame: int, dt: float, period: float) -> tuple[float, float, float]:
        """``(x, y, yaw)`` ``dt`` seconds after ``frame`` (frames ``period`` apart), moving on
        at the frame's velocity and turn rate (differences to the neighbouring frames)."""
        x, y, h = float(self.x[frame]), float(self.y[frame]), float(self.yaw[frame])
        if dt == 0.0:
            return x, y, h
        n = len(self.present)
        before = frame - 1 if frame > 0 and self.present[frame - 1] else frame
        after = frame + 1 if frame + 1 < n and self.present[frame + 1] else frame
        if after == before:
            return x, y, h
        span = (after - before) * period
        vx = (self.x[after] - self.x[before]) / span
        vy = (self.y[after] - self.y[before]) / span
        w = math.remainder(self.yaw[after] - self.yaw[before], 2 * math.pi) / span
        return x + vx * dt, y + vy * dt, h + w * dt

    def circles(self) -> tuple[np.ndarray, float]:
        """Local x offsets of the covering circles and their radius."""
        if self.kind == "pedestrian":
            return np.zeros(1), 0.35
        n = max(1, int(round(self.length / self.width)))
        half = max(self.length / 2.0 - self.width / 2.0, 0.0)
        return np.linspace(-half, half, n), self.width / 2.0 * 1.15 + 0.1


def shapes_at(agents: list[Agent], frame: int, terrain: Terrain, dt: float = 0.0,
              period: float = 0.1) -> tuple[BoxSet, CylinderSet]:
    """World-frame primitives of every agent present at ``frame``, ``dt`` seconds after it."""
    boxes, cyls = [], []
    for a in agents:
        if not a.present[frame]:
            continue
        x, y, h = a.pose_at(frame, dt, period)
        g = float(terrain.height(x, y))
        L, W, H, r = a.length, a.width, a.height, a.reflectance
        if a.kind == "car":
            # Body with wheel-arch clearance below, narrower cabin on top, set back a little.
            boxes.append((x, y, h, L, W, g + 0.25, g + 0.62 * H, 0.0, r, MATERIAL_VEHICLE))
            cx, cy = x - 0.08 * L * math.cos(h), y - 0.08 * L * math.sin(h)
            boxes.append((cx, cy, h, 0.55 * L, W - 0.12, g + 0.62 * H, g + H, 0.0, r,
                          MATERIAL_VEHICLE))
        elif a.kind in ("van", "bus"):
            boxes.append((x, y, h, L, W, g + 0.3, g + H, 0.0, r, MATERIAL_VEHICLE))
        elif a.kind == "cyclist":
            boxes.append((x, y, h, L, 0.18, g + 0.25, g + 1.0, 0.3, r, MATERIAL_VEHICLE))
            cyls.append((x, y, 0.24, g + 0.85, g + H, 0.0, r, MATERIAL_PERSON))
        else:
            cyls.append((x, y, W / 2.0, g, g + H, 0.0, r, MATERIAL_PERSON))
    return BoxSet.of(boxes), CylinderSet.of(cyls)


# --- paths agents follow --------------------------------------------------------------------------

def _dir(a: float) -> np.ndarray:
    return np.array([math.cos(a), math.sin(a)])


def turn_path(node: Intersection, arm_in: float, arm_out: float, lane_offset: float,
              length_in: float, length_out: float, radius: float) -> Path:
    """From arm ``arm_in`` (heading of the arm leaving the centre) into arm ``arm_out``, in the
    right-hand lane ``lane_offset`` metres from the centre lines."""
    c = np.array([node.x, node.y])
    h_in = arm_in + math.pi                          # driving towards the centre
    turn = math.remainder(arm_out - h_in, 2 * math.pi)
    right_in = _dir(h_in - math.pi / 2)
    if abs(turn) < 0.1:
        start = c + _dir(arm_in) * length_in + right_in * lane_offset
        return Path.from_pieces(start[0], start[1], h_in, [(length_in + length_out, 0.0)])
    # The two lane lines meet at the corner the turn cuts.
    p1, u1 = c + right_in * lane_offset, _dir(h_in)
    p2, u2 = c + _dir(arm_out - math.pi / 2) * lane_offset, _dir(arm_out)
    A = np.stack([u1, -u2], 1)
    t1 = np.linalg.solve(A, p2 - p1)[0]
    corner = p1 + t1 * u1
    start = corner - u1 * length_in
    sign = 1.0 if turn > 0 else -1.0
    return Path.from_pieces(start[0], start[1], h_in,
                            [(length_in - radius, 0.0), (radius * abs(turn), sign / radius),
                             (length_out - radius, 0.0)])


def crossing_path(road: Road, s_cross: float, side: int, direction: int, lead_in: float,
                  sidewalk: float) -> Path:
    """A pedestrian walking ``lead_in`` metres along the pavement on ``side`` (+1 left of the
    centre line, -1 right) in ``direction`` (+1 with the road's arc length), crossing the road
    at ``s_cross`` and walking on along the far pavement in the same direction."""
    x, y, h = road.center.at(s_cross)
    lateral = road.half_width + sidewalk / 2.0
    px = float(x) - side * lateral * math.sin(float(h))
    py = float(y) + side * lateral * math.cos(float(h))
    heading = float(h) + (0.0 if direction > 0 else math.pi)
    turn = -side * direction
    rc = 1.0
    start = np.array([px, py]) - _dir(heading) * lead_in
    return Path.from_pieces(start[0], start[1], heading,
                            [(max(lead_in - rc, 0.5), 0.0), (rc * math.pi / 2, turn / rc),
                             (2 * lateral - 2 * rc, 0.0),
                             (rc * math.pi / 2, -turn / rc), (25.0, 0.0)])


# --- the planner ----------------------------------------------------------------------------------

class _Planner:
    def __init__(self, rng: np.random.Generator, net: RoadNetwork, static: StaticScene,
                 ego: EgoTrack, frame_times: np.ndarray, cfg: TrafficConfig) -> None:
        self.rng, self.net, self.static, self.ego, self.cfg = rng, net, static, ego, cfg
        self.t = frame_times
        self.duration = float(frame_times[-1]) + 0.1
        ex, ey, eyaw = ego.footprint_at(frame_times)
        self.ego_xy = np.stack([ex, ey], -1)
        self.ego_yaw = eyaw
        self.ego_s = ego.motion.s_at(frame_times)
        self.accepted: list[Agent] = []
        self._lanes: dict[tuple[int, int, bool], Path] = {}

    def lane(self, road_index: int, k: int, forward: bool) -> Path:
        key = (road_index, k, forward)
        if key not in self._lanes:
            self._lanes[key] = self.net.roads[road_index].lane_path(k, forward)
        return self._lanes[key]

    def pick_kind(self) -> str:
        u = self.rng.random()
        return "bus" if u < self.cfg.p_bus else "van" if u < self.cfg.p_bus + self.cfg.p_van else "car"

    def dims(self, kind: str) -> tuple[float, float, float]:
        t = TYPES[kind]
        return (float(self.rng.uniform(*t.length)), float(self.rng.uniform(*t.width)),
                float(self.rng.uniform(*t.height)))

    def follow(self, kind: str, path: Path, s0: float, p_stop: float = 0.3,
               lateral=None, speed: float | None = None) -> Agent:
        """An agent of ``kind`` driving along ``path`` from ``s0`` at ``t = 0``; ``lateral`` maps
        the arc lengths reached at the frames to an offset to the left (lane changes)."""
        t = TYPES[kind]
        v = speed if speed is not None else float(self.rng.uniform(*t.speed_kmh)) * KMH
        cruise = np.full(len(path.s), v)
        if kind != "pedestrian" and self.rng.random() < 0.3:
            # A slower stretch: a driver easing off, a cyclist on a climb.
            a = float(self.rng.uniform(0, path.length))
            cruise[(path.s > a) & (path.s < a + float(self.rng.uniform(20, 80)))] *= 0.5
        stops = []
        if self.rng.random() < p_stop:
            stops.append(Stop(float(self.rng.uniform(s0, path.length)),
                              float(self.rng.uniform(1.0, 5.0))))
        a_lat = self.cfg.lateral_accel if kind != "bus" else 1.5
        cap = speed_cap(path, cruise, a_lat, t.decel)
        v0 = float(np.interp(max(s0, 0.0), path.s, cap))
        motion = integrate(path, cap, self.duration, s0, v0, stops, t.accel, t.decel, dt=0.05)
        s = motion.s_at(self.t)
        present = (s >= 0.0) & (s <= path.length)
        x, y, h = path.at(s)
        if lateral is not None:
            d = lateral(s)
            dd = np.gradient(d) / np.maximum(np.gradient(s), 1e-3) if len(s) > 1 else 0.0 * s
            x = x - d * np.sin(h)
            y = y + d * np.cos(h)
            h = h + np.arctan(dd)
        L, W, H = self.dims(kind)
        return Agent(kind, L, W, H, float(self.rng.uniform(0.15, 0.5)), present, x, y,
                     np.asarray(h, dtype=np.float64))

    # --- acceptance -------------------------------------------------------------------------
    def _overlaps(self, a: Agent, bx: np.ndarray, by: np.ndarray, byaw: np.ndarray,
                  b_offsets: np.ndarray, b_r: float, b_present: np.ndarray) -> bool:
        both = a.present & b_present
        if not both.any():
            return False
        ao, ar = a.circles()
        ac = _circle_centres(a.x[both], a.y[both], a.yaw[both], ao)
        bc = _circle_centres(bx[both], by[both], byaw[both], b_offsets)
        d2 = ((ac[:, :, None, :] - bc[:, None, :, :]) ** 2).sum(-1)
        return bool((d2 < (ar + b_r) ** 2).any())

    def _hits_static(self, a: Agent) -> bool:
        if not a.present.any():
            return False
        ao, ar = a.circles()
        c = _circle_centres(a.x[a.present], a.y[a.present], a.yaw[a.present], ao).reshape(-1, 2)
        boxes, cyls = self._static_near
        if len(boxes) and boxes.contains_xy(c[:, 0], c[:, 1], margin=ar).any():
            return True
        if len(cyls):
            d2 = (c[:, None, 0] - cyls.cx[None]) ** 2 + (c[:, None, 1] - cyls.cy[None]) ** 2
            if (d2 < (cyls.radius[None] + ar) ** 2).any():
                return True
        return False

    def relevant(self, a: Agent) -> bool:
        if not a.present.any():
            return False
        d = np.hypot(a.x - self.ego_xy[:, 0], a.y - self.ego_xy[:, 1])
        return bool((d[a.present] < self.cfg.relevant_range).any())

    def accept(self, a: Agent, check_static: bool = True) -> bool:
        if not self.relevant(a):
            return False
        # The ego does not react to traffic, so nobody may come closer than a few metres to
        # its front or back (a queue's gap), which keeps it from tailgating or being rammed.
        ego_offsets = np.linspace(-4.5, 5.5, 8)
        if self._overlaps(a, self.ego_xy[:, 0], self.ego_xy[:, 1], self.ego_yaw, ego_offsets, 1.2,
                          np.ones(len(self.t), bool)):
            return False
        for b in self.accepted:
            bo, br = b.circles()
            if self._overlaps(a, b.x, b.y, b.yaw, bo, br, b.present):
                return False
        if check_static and self._hits_static(a):
            return False
        self.accepted.append(a)
        return True

    def prepare_static(self) -> None:
        """Static shapes that low traffic can touch (tree crowns and canopies are above it)."""
        b, c = self.static.boxes, self.static.cylinders
        lo = self.ego_xy.min(0) - self.cfg.relevant_range - 150
        hi = self.ego_xy.max(0) + self.cfg.relevant_range + 150
        bsel = (b.cx > lo[0]) & (b.cx < hi[0]) & (b.cy > lo[1]) & (b.cy < hi[1])
        g = self.ego.terrain.height(c.cx, c.cy)
        csel = (c.cx > lo[0]) & (c.cx < hi[0]) & (c.cy > lo[1]) & (c.cy < hi[1]) & (c.z0 - g < 1.5)
        self._static_near = (b.subset(bsel), c.subset(csel))


def _circle_centres(x, y, yaw, offsets) -> np.ndarray:
    """``(n, k, 2)`` circle centres along each footprint's axis."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([x[:, None] + c * offsets[None], y[:, None] + s * offsets[None]], -1)


def plan_traffic(rng: np.random.Generator, net: RoadNetwork, static: StaticScene, ego: EgoTrack,
                 frame_times: np.ndarray, cfg: TrafficConfig) -> list[Agent]:
    """Parked cars first (they stand where the scene put them), then moving traffic."""
    p = _Planner(rng, net, static, ego, frame_times, cfg)
    p.prepare_static()
    n = len(frame_times)
    for slot in static.parked:
        kind = "van" if rng.random() < 0.12 else "car"
        L, W, H = p.dims(kind)
        a = Agent(kind, L, W, H, float(rng.uniform(0.15, 0.5)), np.ones(n, bool),
                  np.full(n, slot.x), np.full(n, slot.y), np.full(n, slot.yaw))
        p.accept(a, check_static=False)

    density = float(rng.uniform(cfg.density_min, cfg.density_max))
    route = net.route
    s_lo, s_hi = float(p.ego_s[0]), float(p.ego_s[-1])
    per_100m = (s_hi - s_lo + 100.0) / 100.0

    def attempts(expected: float, make) -> None:
        want = int(rng.poisson(expected * density))
        got = tries = 0
        while got < want and tries < 6 * want + 2:
            tries += 1
            agent = make()
            if agent is not None and p.accept(agent):
                got += 1

    def oncoming():
        k = int(rng.integers(route.lanes))
        lane = p.lane(0, k, False)
        # Reversed arc length: spread them over the stretch the ego will see ahead of it.
        s0 = float(rng.uniform(lane.length - s_hi - 120.0 - 8.0 * p.duration,
                               lane.length - s_lo + 10.0))
        return p.follow(p.pick_kind(), lane, s0)

    def same_direction():
        k = int(rng.integers(route.lanes))
        lane = p.lane(0, k, True)
        s0 = float(rng.uniform(s_lo + 20.0, s_hi + 150.0))
        return p.follow(p.pick_kind(), lane, s0)

    def overtaker():
        mean_v = (s_hi - s_lo) / max(p.duration, 1e-6)
        if mean_v < 4.0:
            return None
        w = route.lane_width

        # Round the ego by the lane on its left, or on its right where it drives next to the
        # centre line of a wider road.
        side = 1.0 if ego.lane_index == route.lanes - 1 else -1.0

        def lateral(s: np.ndarray) -> np.ndarray:
            # Pull out 30 m behind the ego, back in 15 m ahead of it (both on the ego's lane).
            gap = s - p.ego_s
            u = np.minimum(np.clip((gap + 30.0) / 15.0, 0.0, 1.0),
                           np.clip((25.0 - gap) / 12.0, 0.0, 1.0))
            return side * w * (3 * u ** 2 - 2 * u ** 3)

        return p.follow("car", ego.lane, s_lo - float(rng.uniform(20.0, 50.0)), p_stop=0.0,
                        lateral=lateral, speed=mean_v + float(rng.uniform(3.0, 6.0)))

    def alongside():
        if route.lanes < 2:
            return None
        mean_v = (s_hi - s_lo) / max(p.duration, 1e-6)
        k = int(rng.integers(route.lanes - 1))
        lane = p.lane(0, k + (k >= ego.lane_index), True)      # any lane but the ego's
        # From half a car length to three ahead of the ego, like the real sample's: a van right
        # beside the sensor would hide half the turn.
        x, y, _ = ego.lane.at(s_lo + float(rng.uniform(5.0, 15.0)))
        speed = max(mean_v * float(rng.uniform(0.9, 1.15)), 2.0)
        return p.follow(p.pick_kind(), lane, lane.project(float(x), float(y)), p_stop=0.0,
                        speed=speed)

    def cyclist():
        forward = rng.random() < 0.6
        lane = p.lane(0, route.lanes - 1, forward)
        path = lane.offset(-(route.lane_width / 2.0 - 0.7))
        s0 = float(rng.uniform(s_lo - 30.0, s_hi + 60.0))
        s0 = s0 if forward else path.length - s0
        return p.follow("cyclist", path, s0, p_stop=0.1)

    def walker():
        road_index = int(rng.integers(len(net.roads))) if rng.random() < 0.3 else 0
        road = net.roads[road_index]
        side = 1 if rng.random() < 0.5 else -1
        # The pavement's house side: bins and posts stand on its kerb side.
        path = road.center.offset(side * (road.half_width + static.sidewalk_width * 0.6))
        if rng.random() < 0.5:
            path = path.reversed()
        if road_index == 0:
            centre = float(rng.uniform(s_lo - 20.0, s_hi + 60.0))
            x, y, _ = route.center.at(centre)
            s0 = path.project(float(x), float(y))
        else:
            s0 = float(rng.uniform(0.0, path.length))
        return p.follow("pedestrian", path, s0, p_stop=0.2)

    def crosser():
        i = int(rng.integers(len(p.t)))
        s_x = float(p.ego_s[i] + rng.uniform(12.0, 60.0))
        x, y, _ = ego.lane.at(s_x)
        s_c = route.center.project(float(x), float(y))
        speed = float(rng.uniform(*TYPES["pedestrian"].speed_kmh)) * KMH
        t_star = float(p.t[i])
        lead = min(speed * t_star + float(rng.uniform(0.0, 5.0)), 60.0)
        side, direction = (1 if rng.random() < 0.5 else -1), (1 if rng.random() < 0.5 else -1)
        path = crossing_path(route, s_c, side, direction, lead, static.sidewalk_width)
        return p.follow("pedestrian", path, max(0.0, lead - speed * t_star), p_stop=0.0,
                        speed=speed)

    def cross_traffic(node: Intersection):
        def make():
            arm_in = node.arms[int(rng.integers(len(node.arms)))]
            arm_out = node.arms[int(rng.integers(len(node.arms)))]
            if _same_arm(arm_in, arm_out) or (_is_route_arm(node, arm_in)
                                              and _is_route_arm(node, arm_out)):
                return None     # route to route is the same- and oncoming traffic's job
            turn = math.remainder(arm_out - arm_in - math.pi, 2 * math.pi)
            radius = float(rng.uniform(6.0, 8.0)) if turn < -0.1 else float(rng.uniform(10.0, 14.0))
            k = int(rng.integers(route.lanes))
            # The route bends away beyond its straight approach: on its arms the turn is cut
            # short and joined to the route's lane.
            len_in = 20.0 if _is_route_arm(node, arm_in) else 100.0
            len_out = 20.0 if _is_route_arm(node, arm_out) else 100.0
            path = turn_path(node, arm_in, arm_out, route.lane_offset(k), len_in, len_out,
                             radius if abs(turn) > 0.1 else 0.0)
            if _is_route_arm(node, arm_in):
                # arms[0] points back along the route: arriving on it is driving forward.
                lane = p.lane(0, k, _same_arm(arm_in, node.arms[0]))
                path = _join(lane, path, before=True)
            if _is_route_arm(node, arm_out):
                lane = p.lane(0, k, _same_arm(arm_out, node.arms[1]))
                path = _join(lane, path, before=False)
            kind = "cyclist" if rng.random() < 0.1 else p.pick_kind()
            # Start them so that they reach the intersection while the ego is around.
            s_node = path.project(node.x, node.y)
            s0 = s_node - float(rng.uniform(-40.0, 40.0 + 10.0 * p.duration))
            return p.follow(kind, path, s0, p_stop=0.2)
        return make

    generators = [(cfg.oncoming * per_100m, oncoming),
                  (cfg.same_direction * per_100m, same_direction),
                  (cfg.overtakers * per_100m, overtaker), (cfg.alongside * per_100m, alongside),
                  (cfg.cyclists * per_100m, cyclist),
                  (cfg.walkers * per_100m, walker), (cfg.crossers * per_100m, crosser)]
    for node in net.intersections:
        if s_lo - 100 < node.s_route < s_hi + 100:
            generators.append((cfg.cross_per_intersection, cross_traffic(node)))
    for expected, make in generators:
        attempts(expected, make)
    return p.accepted


def _is_route_arm(node: Intersection, arm: float) -> bool:
    return _same_arm(arm, node.arms[0]) or _same_arm(arm, node.arms[1])


def _join(lane: Path, turn: Path, before: bool) -> Path:
    """``turn`` preceded (``before``) or followed by the part of ``lane`` it meets."""
    if before:
        s_j = lane.project(*turn.xy[0])
        head = lane.xy[lane.s < s_j - 0.3]
        return Path.from_samples(np.concatenate([head, turn.xy]))
    s_j = lane.project(*turn.xy[-1])
    return Path.from_samples(np.concatenate([turn.xy, lane.xy[lane.s > s_j + 0.3]]))


def _same_arm(a: float, b: float) -> bool:
    return abs(math.remainder(a - b, 2 * math.pi)) < 0.1
