"""Static structure along the roads: building fronts, walls, fences, hedges, trees, poles,
street furniture, and the slots of parked cars.

Each side of each road is cut into blocks of a random *frontage* (urban: contiguous building
fronts near the pavement; residential: fences, walls or hedges with houses set back and trees;
open: vegetation and the odd wall; field: open ground with a lone tree or bush, a tree line or
buildings far back), with a second row of buildings or trees behind. Nothing
may stand on a road surface (any road's, so corners of intersections stay clear); only parked
cars use the parking lanes. Only structure within lidar range of the ego's track is built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ogm_infer.config_dict import DictConfig
from .primitives import (MATERIAL_BUILDING, MATERIAL_FENCE, MATERIAL_POLE, MATERIAL_VEGETATION,
                         MATERIAL_WALL, BoxSet, CylinderSet)
from .roads import PARKING_LANE_M, Road, RoadNetwork
from .terrain import Terrain

FRONTAGES = ("urban", "residential", "open", "field")


@dataclass(frozen=True)
class SceneConfig(DictConfig):
    """Densities and sizes of static structure. Lengths in metres."""

    # urban, residential, open, field. The real sample looks over a field on one side: streets
    # lined on both sides see too few far returns and too few visible cells.
    frontage_weights: tuple[float, ...] = (0.15, 0.35, 0.2, 0.3)
    block_min: float = 30.0
    block_max: float = 90.0
    sidewalk_min: float = 2.0
    sidewalk_max: float = 5.0
    pole_spacing_min: float = 18.0
    pole_spacing_max: float = 40.0
    parked_occupancy: float = 0.4      # share of parking slots holding a car
    furniture_spacing: float = 25.0     # mean metres between bins, bollards, signs, benches
    corridor: float = 130.0             # structure farther than this from the ego's track is skipped
    # The ground's small-scale shape (:mod:`ogm_datasets.sim.surface`); per drive, camber and
    # cover are drawn from 0 to their maximum, the kerb between its bounds.
    camber_max: float = 0.025           # the road's cross fall, m/m
    kerb_min: float = 0.08
    kerb_max: float = 0.16
    verge_relief: float = 0.12          # sd of the verge's rolling offsets ...
    verge_relief_scale: float = 10.0    # ... at this horizontal scale
    cover_max: float = 0.6              # share of the verge under low vegetation ...
    cover_height: float = 0.45          # ... up to this tall, within this of the pavement
    cover_band: float = 8.0             # (farther out, fields are grazed or mown: only rough)
    roughness: float = 0.03             # sd of the verge's grain (roads, pavements: a third)

    def __post_init__(self) -> None:
        w = self.frontage_weights
        if len(w) != len(FRONTAGES) or min(w) < 0 or sum(w) <= 0:
            raise ValueError(f"SceneConfig.frontage_weights must be {len(FRONTAGES)} non-negative "
                             f"weights ({', '.join(FRONTAGES)}), got {w}")
        if not 0 < self.block_min <= self.block_max:
            raise ValueError("SceneConfig needs 0 < block_min <= block_max")
        if not 0 < self.sidewalk_min <= self.sidewalk_max:
            raise ValueError("SceneConfig needs 0 < sidewalk_min <= sidewalk_max")
        if not self.furniture_spacing > 0:
            raise ValueError(f"SceneConfig.furniture_spacing must be positive, got {self.furniture_spacing}")
        if not 0 < self.pole_spacing_min <= self.pole_spacing_max:
            raise ValueError("SceneConfig needs 0 < pole_spacing_min <= pole_spacing_max")
        if not 0.0 <= self.parked_occupancy <= 1.0:
            raise ValueError(f"SceneConfig.parked_occupancy must be in [0, 1], got {self.parked_occupancy}")
        if not self.corridor > 0:
            raise ValueError(f"SceneConfig.corridor must be positive, got {self.corridor}")
        if not 0 <= self.kerb_min <= self.kerb_max:
            raise ValueError("SceneConfig needs 0 <= kerb_min <= kerb_max")
        if not 0.0 <= self.cover_max <= 1.0:
            raise ValueError(f"SceneConfig.cover_max must be in [0, 1], got {self.cover_max}")
        for name in ("camber_max", "verge_relief", "verge_relief_scale", "cover_height",
                     "cover_band", "roughness"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"SceneConfig.{name} must be non-negative, got {getattr(self, name)}")


@dataclass(frozen=True)
class ParkedSlot:
    """A parked vehicle's footprint centre and heading (world frame)."""

    x: float
    y: float
    yaw: float


@dataclass(frozen=True, eq=False)
class StaticScene:
    boxes: BoxSet
    cylinders: CylinderSet
    parked: tuple[ParkedSlot, ...]
    sidewalk_width: float


def build_static(rng: np.random.Generator, net: RoadNetwork, terrain: Terrain,
                 track_xy: np.ndarray, cfg: SceneConfig) -> StaticScene:
    """Structure along every road within ``cfg.corridor`` of ``track_xy (N, 2)``."""
    sidewalk = float(rng.uniform(cfg.sidewalk_min, cfg.sidewalk_max))
    boxes: list[tuple] = []
    cyls: list[tuple] = []
    parked: list[ParkedSlot] = []
    track = track_xy[:: max(1, len(track_xy) // 400)]
    for road in net.roads:
        near = _near_track(road, track, cfg.corridor)
        for side in (1, -1):
            _build_side(rng, road, side, near, sidewalk, cfg, boxes, cyls, parked)

    box_set, cyl_set = BoxSet.of(boxes), CylinderSet.of(cyls)
    # Nothing may stand on any road (a building of one road may reach into a cross road).
    if len(box_set):
        # A 9 x 3 lattice over each footprint: a cross road cannot slip between samples.
        u, v = np.meshgrid(np.linspace(-0.5, 0.5, 9), np.linspace(-0.5, 0.5, 3), indexing="ij")
        lu = box_set.length[:, None] * u.ravel()[None]
        lv = box_set.width[:, None] * v.ravel()[None]
        c, s = np.cos(box_set.yaw)[:, None], np.sin(box_set.yaw)[:, None]
        pts = np.stack([box_set.cx[:, None] + c * lu - s * lv,
                        box_set.cy[:, None] + s * lu + c * lv], -1)
        clear = net.clearance(pts.reshape(-1, 2)).reshape(len(box_set), -1).min(axis=1)
        box_set = box_set.subset(clear > 0.3)
    if len(cyl_set):
        clear = net.clearance(np.stack([cyl_set.cx, cyl_set.cy], -1)) - cyl_set.radius
        cyl_set = cyl_set.subset(clear > 0.2)
    if parked:
        pxy = np.array([[p.x, p.y] for p in parked])
        clear = net.clearance(pxy, include_parking=False)
        # A slot next to an intersection would block the cross road: it must keep to its lane.
        own = np.array([_own_road_clear(net, p) for p in parked])
        parked = [p for p, c, o in zip(parked, clear, own) if c > 0.5 and o]
    box_set, cyl_set = _ground(box_set, cyl_set, terrain)
    return StaticScene(box_set, cyl_set, tuple(parked), sidewalk)


def _own_road_clear(net: RoadNetwork, slot: ParkedSlot) -> bool:
    """A parked car lies within one road's parking lane and off every other road's surface."""
    p = np.array([[slot.x, slot.y]])
    inside = [road for road in net.roads if road.center.distance_to(p)[0] < road.half_width]
    return len(inside) <= 1


def _near_track(road: Road, track: np.ndarray, corridor: float) -> np.ndarray:
    """``(M,)`` bool: centre-line samples within ``corridor`` of the ego's track."""
    d = np.full(len(road.center.s), np.inf)
    for i in range(0, len(track), 64):
        chunk = track[i:i + 64]
        d2 = ((road.center.xy[:, None, :] - chunk[None]) ** 2).sum(-1).min(axis=1)
        d = np.minimum(d, np.sqrt(d2))
    return d < corridor


def _frame_at(road: Road, s: float, lateral: float) -> tuple[float, float, float]:
    """World ``(x, y, heading)`` of the point ``lateral`` metres left of the centre line at ``s``."""
    x, y, h = road.center.at(s)
    return float(x - lateral * math.sin(h)), float(y + lateral * math.cos(h)), float(h)


def _build_side(rng, road: Road, side: int, near: np.ndarray, sidewalk: float, cfg: SceneConfig,
                boxes: list, cyls: list, parked: list) -> None:
    kerb = road.half_width
    length = road.center.length
    s = 0.0
    weights = np.asarray(cfg.frontage_weights) / sum(cfg.frontage_weights)
    while s < length:
        block = float(rng.uniform(cfg.block_min, cfg.block_max))
        s_end = min(length, s + block)
        idx = np.searchsorted(road.center.s, [s, s_end])
        if near[min(idx[0], len(near) - 1):min(idx[1] + 1, len(near))].any():
            kind = FRONTAGES[int(rng.choice(len(FRONTAGES), p=weights))]
            _frontage(rng, road, side, s, s_end, kerb + sidewalk, kind, boxes, cyls)
        s = s_end
    _street_furniture(rng, road, side, near, kerb, cfg, boxes, cyls)
    # Poles along the kerb, parked cars along the parking lane.
    s = float(rng.uniform(0, cfg.pole_spacing_max))
    while s < length:
        if near[min(np.searchsorted(road.center.s, s), len(near) - 1)]:
            x, y, _ = _frame_at(road, s, side * (kerb + 0.5))
            r = float(rng.uniform(0.08, 0.2))
            cyls.append((x, y, r, -0.5, float(rng.uniform(4.0, 9.0)), 0.0,
                         float(rng.uniform(0.3, 0.6)), MATERIAL_POLE))
        s += float(rng.uniform(cfg.pole_spacing_min, cfg.pole_spacing_max))
    if road.parking:
        s = float(rng.uniform(0, 6))
        while s < length:
            slot = float(rng.uniform(5.5, 7.0))
            if near[min(np.searchsorted(road.center.s, s), len(near) - 1)] \
                    and rng.random() < cfg.parked_occupancy:
                lateral = side * (road.carriageway_half_width + PARKING_LANE_M / 2.0)
                x, y, h = _frame_at(road, s, lateral)
                # Parked cars face the direction of their side's traffic, give or take a little.
                yaw = h + (0.0 if side < 0 else math.pi) + float(rng.normal(0, 0.03))
                parked.append(ParkedSlot(x, y, yaw))
            s += slot


def _frontage(rng, road: Road, side: int, s0: float, s1: float, edge: float, kind: str,
              boxes: list, cyls: list) -> None:
    """Fill ``s0 .. s1`` on one side, starting ``edge`` metres from the centre line."""
    if kind == "urban":
        setback = float(rng.uniform(8.0, 20.0))
        _row_of_buildings(rng, road, side, s0, s1, edge + setback, (6.0, 25.0), (4.0, 20.0),
                          (0.0, 8.0), boxes)
    elif kind == "residential":
        barrier = ("fence", "wall", "hedge")[int(rng.integers(3))]
        _barrier(rng, road, side, s0, s1, edge + float(rng.uniform(0.0, 1.0)), barrier, boxes)
        house = float(rng.uniform(15.0, 30.0))
        _row_of_buildings(rng, road, side, s0, s1, edge + house,
                          (7.0, 15.0), (4.0, 9.0), (3.0, 10.0), boxes)
        _trees(rng, road, side, s0, s1, edge + 0.6, (6.0, 14.0), cyls)
        _shrubbery(rng, road, side, s0, s1, edge + 2.5, edge + house - 1.0, cyls, per_metre=0.8)
    elif kind == "open":
        _trees(rng, road, side, s0, s1, edge + float(rng.uniform(8.0, 20.0)), (6.0, 20.0), cyls)
        if rng.random() < 0.3:
            _barrier(rng, road, side, s0, s1, edge + float(rng.uniform(0.0, 1.0)), "wall", boxes)
        # Scrub set back from the pavement: on the real sample nothing but a wall stands
        # within 20 m beside the road at the height of the lower upper beams.
        near = edge + float(rng.uniform(8.0, 16.0))
        _shrubbery(rng, road, side, s0, s1, near, near + float(rng.uniform(4.0, 10.0)), cyls)
    else:
        if rng.random() < 0.15:
            _barrier(rng, road, side, s0, s1, edge + float(rng.uniform(0.0, 2.0)), "fence", boxes)
        _trees(rng, road, side, s0, s1, edge + float(rng.uniform(10.0, 30.0)), (15.0, 45.0), cyls)
        if rng.random() < 0.2:
            _bushes(rng, road, side, s0, s1, edge + float(rng.uniform(4.0, 20.0)), cyls, (6.0, 25.0))
        if rng.random() < 0.5:
            _row_of_buildings(rng, road, side, s0, s1, edge + float(rng.uniform(15.0, 35.0)),
                              (8.0, 30.0), (4.0, 15.0), (2.0, 10.0), boxes)
        else:
            _trees(rng, road, side, s0, s1, edge + float(rng.uniform(15.0, 35.0)), (3.0, 7.0), cyls)
        return
    # Streets are not lined by a void: a second row stands farther back (seen far down gaps
    # and over low front rows by the upper beams). On the real sample the beams within 3
    # degrees of the horizon come back from 25-50 m in almost every direction.
    if rng.random() < 0.6:
        _row_of_buildings(rng, road, side, s0, s1, edge + float(rng.uniform(20.0, 35.0)),
                          (10.0, 30.0), (6.0, 25.0), (1.0, 8.0), boxes)
    else:
        _trees(rng, road, side, s0, s1, edge + float(rng.uniform(20.0, 35.0)), (3.0, 7.0), cyls)


def _row_of_buildings(rng, road, side, s0, s1, front, length_range, height_range, gap_range,
                      boxes: list) -> None:
    s = s0 + float(rng.uniform(*gap_range))
    while s < s1:
        length = min(float(rng.uniform(*length_range)), s1 - s)
        if length < 4.0:
            break
        depth = float(rng.uniform(8.0, 16.0))
        x, y, h = _frame_at(road, s + length / 2.0, side * (front + depth / 2.0))
        boxes.append((x, y, h, length, depth, -2.0, float(rng.uniform(*height_range)), 0.0,
                      float(rng.uniform(0.2, 0.45)), MATERIAL_BUILDING))
        s += length + float(rng.uniform(*gap_range))


def _barrier(rng, road, side, s0, s1, offset, kind: str, boxes: list) -> None:
    """Fences, walls and hedges in short straight pieces (so they follow curves and slopes),
    with gaps for gates and driveways."""
    thickness, height, porosity, refl, material = {
        # Mostly low: over a front garden's fence or wall the upper beams see its shrubs and
        # the houses 20-40 m away, as on the real sample.
        "fence": (0.08, float(rng.uniform(0.8, 1.6)), 0.5, 0.4, MATERIAL_FENCE),
        "wall": (0.3, float(rng.uniform(0.5, 1.6)), 0.0, 0.35, MATERIAL_WALL),
        "hedge": (float(rng.uniform(0.6, 1.2)), float(rng.uniform(0.7, 1.6)), 0.45, 0.5,
                  MATERIAL_VEGETATION),
    }[kind]
    s = s0
    while s < s1:
        run = min(float(rng.uniform(8.0, 25.0)), s1 - s)
        piece = 5.0
        for k in range(max(1, int(round(run / piece)))):
            a = s + k * piece
            b = min(a + piece, s + run)
            if b - a < 0.5:
                break
            x, y, h = _frame_at(road, 0.5 * (a + b), side * (offset + thickness / 2.0))
            boxes.append((x, y, h, b - a, thickness, -0.5, height, porosity, refl, material))
        s += run + (float(rng.uniform(3.0, 6.0)) if rng.random() < 0.5 else 0.0)


def _trees(rng, road, side, s0, s1, offset, spacing, cyls: list) -> None:
    s = s0 + float(rng.uniform(0.0, spacing[1]))
    while s < s1:
        x, y, _ = _frame_at(road, s, side * (offset + float(rng.normal(0, 0.3))))
        trunk_top = float(rng.uniform(2.2, 3.5))
        crown = float(rng.uniform(1.5, 3.5))
        cyls.append((x, y, float(rng.uniform(0.12, 0.3)), -0.5, trunk_top + 0.3, 0.0,
                     float(rng.uniform(0.3, 0.5)), MATERIAL_VEGETATION))
        cyls.append((x, y, crown, trunk_top, trunk_top + float(rng.uniform(2.5, 6.0)), 0.45,
                     float(rng.uniform(0.4, 0.6)), MATERIAL_VEGETATION))
        s += float(rng.uniform(*spacing))


def _street_furniture(rng, road: Road, side: int, near: np.ndarray, kerb: float,
                      cfg: SceneConfig, boxes: list, cyls: list) -> None:
    """Bins, bollards, sign posts, benches and cabinets on the kerb side of the pavement: the
    small clutter real grids are full of."""
    s = float(rng.uniform(0.0, cfg.furniture_spacing))
    while s < road.center.length:
        if near[min(np.searchsorted(road.center.s, s), len(near) - 1)]:
            kind = int(rng.integers(5))
            lateral = side * (kerb + float(rng.uniform(0.3, 0.7)))
            x, y, h = _frame_at(road, s, lateral)
            refl = float(rng.uniform(0.2, 0.6))
            if kind == 0:      # litter bin
                cyls.append((x, y, 0.3, -0.3, 1.0, 0.0, refl, MATERIAL_WALL))
            elif kind == 1:    # bollard
                cyls.append((x, y, 0.08, -0.3, 0.9, 0.0, refl, MATERIAL_POLE))
            elif kind == 2:    # sign post (the plate is above the obstacle band)
                cyls.append((x, y, 0.04, -0.3, 2.6, 0.0, refl, MATERIAL_POLE))
                boxes.append((x, y, h, 0.6, 0.05, 2.0, 2.6, 0.0, 0.8, MATERIAL_POLE))
            elif kind == 3:    # bench, along the kerb
                boxes.append((x, y, h, 1.8, 0.6, -0.3, 0.8, 0.3, refl, MATERIAL_WALL))
            else:              # street cabinet
                boxes.append((x, y, h, 0.9, 0.5, -0.3, 1.3, 0.0, refl, MATERIAL_WALL))
        s += float(rng.uniform(0.3, 1.7)) * cfg.furniture_spacing


def _bushes(rng, road, side, s0, s1, offset, cyls: list,
            spacing: tuple[float, float] = (2.0, 10.0)) -> None:
    s = s0 + float(rng.uniform(0.0, spacing[1]))
    while s < s1:
        r = float(rng.uniform(0.4, 1.5))
        x, y, _ = _frame_at(road, s, side * (offset + r))
        # Loose foliage: the real sample's shrubbery shows as clusters of occupied cells, most of
        # them behind a nearer return.
        cyls.append((x, y, r, -0.5, float(rng.uniform(0.6, 2.0)), 0.5,
                     float(rng.uniform(0.4, 0.6)), MATERIAL_VEGETATION))
        s += float(rng.uniform(*spacing))


def _shrubbery(rng, road, side, s0, s1, near, far, cyls: list, per_metre: float = 0.4) -> None:
    """Shrubs scattered over the band ``near .. far`` metres from the centre line (front
    gardens, scrub): the real sample's grids are speckled with their cells, most of them
    behind a nearer return."""
    if far <= near:
        return
    n = int(rng.poisson(per_metre * (s1 - s0) * min(far - near, 10.0) / 5.0))
    for s, lateral in zip(rng.uniform(s0, s1, n), rng.uniform(near, far, n)):
        r = float(rng.uniform(0.3, 1.2))
        x, y, _ = _frame_at(road, float(s), side * float(lateral + r))
        cyls.append((x, y, r, -0.5, float(rng.uniform(0.5, 2.2)), 0.5,
                     float(rng.uniform(0.4, 0.6)), MATERIAL_VEGETATION))


def _ground(boxes: BoxSet, cyls: CylinderSet, terrain: Terrain) -> tuple[BoxSet, CylinderSet]:
    """Heights above were relative to the ground; stand every shape on the terrain."""
    gb = terrain.height(boxes.cx, boxes.cy)
    gc = terrain.height(cyls.cx, cyls.cy)
    boxes = BoxSet(boxes.cx, boxes.cy, boxes.yaw, boxes.length, boxes.width, boxes.z0 + gb,
                   boxes.z1 + gb, boxes.porosity, boxes.reflectance, boxes.material)
    cyls = CylinderSet(cyls.cx, cyls.cy, cyls.radius, cyls.z0 + gc, cyls.z1 + gc, cyls.porosity,
                       cyls.reflectance, cyls.material)
    return boxes, cyls
