"""KITTI ``tracklet_labels.xml``: labelled object boxes per frame, and their grid footprints.

The file is the devkit's boost-serialisation XML::

    <tracklets><count>N</count><item_version>1</item_version>
      <item><objectType>Car</objectType><h/><w/><l/><first_frame>F</first_frame>
        <poses><count>M</count><item_version>2</item_version>
          <item><tx/><ty/><tz/><rx/><ry/><rz/><state/><occlusion/><occlusion_kf/>
                <truncation/><amt_occlusion/>...</item> ... (frames F .. F+M-1)
        </poses><finished>1</finished></item> ...
    </tracklets>

Poses are in each frame's Velodyne frame: ``(tx, ty, tz)`` is the centre of the box's *bottom*
face, ``rz`` its yaw about +z (``rx``, ``ry`` are zero in KITTI), ``l`` runs along the box's own
x axis, ``w`` along y, ``h`` up. Boxes are kept whatever their camera truncation: the lidar grid
sees objects outside the image too.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ogm_infer.errors import FormatError
from ogm_infer.geometry import GridSpec

POSE_FIELDS = ("tx", "ty", "tz", "rx", "ry", "rz")
# fillPoly takes integer vertices; 8 fractional bits keep footprints accurate to 1/256 cell.
_SHIFT = 8


class TrackletFormatError(FormatError):
    """``tracklet_labels.xml`` is missing fields or inconsistent; the message names the file."""


@dataclass(frozen=True)
class Tracklet:
    """One labelled object over consecutive frames ``first_frame .. first_frame + len(poses) - 1``.
    ``poses`` is ``(M, 6)`` tx, ty, tz, rx, ry, rz; ``truncation`` and ``occlusion`` are ``(M,)``
    ints as KITTI codes them."""

    object_type: str
    height: float
    width: float
    length: float
    first_frame: int
    poses: np.ndarray
    truncation: np.ndarray
    occlusion: np.ndarray

    @property
    def last_frame(self) -> int:
        return self.first_frame + len(self.poses) - 1


@dataclass(frozen=True)
class Box:
    """An object box in one frame's Velodyne frame: bottom-face centre, yaw about +z, size."""

    track_id: int
    object_type: str
    x: float
    y: float
    z: float
    yaw: float
    length: float
    width: float
    height: float
    truncation: int = 0
    occlusion: int = 0

    def footprint(self) -> np.ndarray:
        """``(4, 2)`` metric (x, y) corners of the box's ground footprint, counter-clockwise."""
        hl, hw = self.length / 2.0, self.width / 2.0
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return local @ np.array([[c, s], [-s, c]]) + np.array([self.x, self.y])


def _child(elem: ET.Element, tag: str, path: Path, where: str) -> ET.Element:
    found = elem.find(tag)
    if found is None:
        raise TrackletFormatError(f"{path}: {where} has no <{tag}>")
    return found


def _number(elem: ET.Element, tag: str, path: Path, where: str, kind: type = float):
    text = (_child(elem, tag, path, where).text or "").strip()
    try:
        value = kind(float(text)) if kind is int else kind(text)
    except ValueError:
        raise TrackletFormatError(f"{path}: {where} <{tag}> is not a number: {text!r}") from None
    if not math.isfinite(value):
        raise TrackletFormatError(f"{path}: {where} <{tag}> is not finite: {text!r}")
    return value


def _count(elem: ET.Element, items: list[ET.Element], path: Path, where: str) -> None:
    count = elem.find("count")
    if count is None:
        return
    text = (count.text or "").strip()
    if not text.isdigit():
        raise TrackletFormatError(f"{path}: {where} <count> is not a count: {text!r}")
    if int(text) != len(items):
        raise TrackletFormatError(f"{path}: {where} <count> says {text} but holds {len(items)} items")


def parse_tracklets(path: str | Path) -> list[Tracklet]:
    """All tracklets of a ``tracklet_labels.xml``, in file order (the order is the track id)."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise TrackletFormatError(f"{path}: tracklet file missing") from None
    except ET.ParseError as e:
        raise TrackletFormatError(f"{path}: not well-formed XML ({e})") from None
    container = root if root.tag == "tracklets" else root.find("tracklets")
    if container is None:
        raise TrackletFormatError(f"{path}: no <tracklets> element")
    items = container.findall("item")
    _count(container, items, path, "<tracklets>")
    out = []
    for n, item in enumerate(items):
        where = f"tracklet {n}"
        object_type = (_child(item, "objectType", path, where).text or "").strip()
        if not object_type:
            raise TrackletFormatError(f"{path}: {where} has an empty <objectType>")
        size = {k: _number(item, k, path, where) for k in ("h", "w", "l")}
        if min(size.values()) <= 0:
            raise TrackletFormatError(f"{path}: {where} has a non-positive size {size}")
        first = _number(item, "first_frame", path, where, int)
        if first < 0:
            raise TrackletFormatError(f"{path}: {where} <first_frame> is negative ({first})")
        poses_elem = _child(item, "poses", path, where)
        pose_items = poses_elem.findall("item")
        _count(poses_elem, pose_items, path, f"{where} <poses>")
        poses = np.array([[_number(p, k, path, f"{where} pose {i}") for k in POSE_FIELDS]
                          for i, p in enumerate(pose_items)], dtype=np.float64).reshape(-1, 6)

        def codes(tag: str) -> np.ndarray:
            return np.array([_number(p, tag, path, f"{where} pose {i}", int)
                             if p.find(tag) is not None else 0
                             for i, p in enumerate(pose_items)], dtype=np.int64)

        out.append(Tracklet(object_type=object_type, height=size["h"], width=size["w"],
                            length=size["l"], first_frame=first, poses=poses,
                            truncation=codes("truncation"), occlusion=codes("occlusion")))
    return out


def boxes_at_frame(tracklets: list[Tracklet], frame: int) -> list[Box]:
    """Boxes of every tracklet present at ``frame``; ``track_id`` is the tracklet's index."""
    boxes = []
    for tid, t in enumerate(tracklets):
        if t.first_frame <= frame <= t.last_frame:
            k = frame - t.first_frame
            tx, ty, tz, _, _, rz = t.poses[k]
            boxes.append(Box(track_id=tid, object_type=t.object_type, x=float(tx), y=float(ty),
                             z=float(tz), yaw=float(rz), length=t.length, width=t.width,
                             height=t.height, truncation=int(t.truncation[k]),
                             occlusion=int(t.occlusion[k])))
    return boxes


def boxes_to_mask(boxes: list[Box], spec: GridSpec) -> np.ndarray:
    """``(H, W)`` bool, True in every cell a box footprint overlaps, partly covered boundary
    cells included (OpenCV's fill is conservative at the edges), so that a mask never misses
    cells of a small object such as a pedestrian."""
    mask = np.zeros(spec.shape, dtype=np.uint8)
    if not boxes:
        return mask.astype(bool)
    M = spec.pixel_from_metric()
    polys = []
    for b in boxes:
        corners = b.footprint()
        uv = corners @ M[:2, :2].T + M[:2, 2]
        polys.append(np.rint(uv * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2))
    cv2.fillPoly(mask, polys, 1, lineType=cv2.LINE_8, shift=_SHIFT)
    return mask.astype(bool)
