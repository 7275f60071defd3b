"""ROS bags without a ROS installation: lidar drives read from ROS 1 / ROS 2 bags (sqlite3, MCAP)
with ``rosbags``, and the message conversions ``kitti2bag`` and ``ogm-predict``'s forecast bag share.

A drive in a bag is a ``sensor_msgs/PointCloud2`` topic plus the sensor's pose in a fixed
odometry frame, from ``tf`` / ``tf_static`` or from a ``nav_msgs/Odometry`` topic (its
``header.frame_id -> child_frame_id`` transform, joined to the sensor frame through ``tf``).
:class:`BagDrive` offers what :class:`~ogm_datasets.kitti.KittiDrive` offers the segment
builder and ``ogm-predict`` (scans on demand, timestamps, SE(2) sensor poses in the convention of
:mod:`ogm_infer.geometry`), so a bag replays exactly as a KITTI folder does.

PointCloud2 fields are read by name and offset (:func:`cloud_points`): any layout holding
``x``, ``y``, ``z`` of any numeric type, with or without intensity, ring, time or padding; points
with a non-finite coordinate (the holes of organised clouds) are dropped.

Topics and frames have defaults (:class:`BagTopics`); when the bag does not hold what they name,
the error lists what it does hold. ``rosbags`` is imported only when a bag is opened or written
(the ``[ros]`` extra), so the rest of the tooling runs without it.

The sensor setup a bag records (:func:`recorded_setup`): the mounting height as the sensor's
height above a ground frame (REP 120's ``base_footprint``) in ``tf``, and the camera field of
view that bounds the grids from a ``sensor_msgs/CameraInfo`` topic and the ``tf`` rotation from
the sensor into the camera's optical frame. :func:`resolve_setup` compares it with the model's.
The lidar itself where the driver records it (:meth:`BagDrive.recorded_lidar`): Ouster's ROS
driver (ouster-ros) publishes the unit's metadata JSON as a ``std_msgs/String`` on
``/ouster/metadata``, read with :func:`ogm_infer.lidar_presets.ouster_lidar_spec` (its own beam
angles and lidar mode). Velodyne drivers record no such metadata.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ogm_infer.config_dict import DictConfig
from ogm_infer.errors import ConfigError, ConfigMismatch, FormatError, InputError, OGMError
from ogm_infer.geometry import Pose2D
from ogm_infer.lidar_presets import ouster_lidar_spec
from ogm_infer.lidar_spec import LidarSpec
from ogm_infer.scan_to_grid import SensorSetup
from .kitti import horizontal_fov

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
STRING = "std_msgs/msg/String"
# Where ouster-ros publishes the unit's metadata JSON (ROS 1 and ROS 2 drivers alike).
OUSTER_METADATA_TOPIC = "/ouster/metadata"
# sensor_msgs/PointField datatypes -> numpy type codes.
POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
INTENSITY_FIELDS = ("intensity", "reflectance", "i")
SETUP_FIELDS = ("sensor_height", "fov_center_deg", "fov_width_deg")
STORAGES = ("mcap", "sqlite3")


class RosSupportMissing(OGMError, ImportError):
    """``rosbags`` (the ``[ros]`` extra) is not installed."""


class BagError(FormatError):
    """A bag that is missing, unreadable, or lacks the topics, frames or poses asked for; the
    message names the bag and lists what it holds."""


class NoTransformAt(BagError):
    """No transform at the asked time: before the first, after the last, or across a gap."""

    def __init__(self, message: str, kind: str) -> None:
        super().__init__(message)
        self.kind = kind


class PointCloudError(InputError):
    """A ``sensor_msgs/PointCloud2`` that cannot be read as points: no x/y/z field, an unknown
    datatype, fields outside the point, or data shorter than its header says."""


class SetupMismatch(ConfigMismatch):
    """A bag recorded with another sensor setup (mounting height, field of view) than the model
    was trained for, and no setup given on the command line."""


def rosbags_modules() -> Any:
    """The ``rosbags`` package, or :class:`RosSupportMissing` saying how to install it."""
    try:
        import rosbags.highlevel  # noqa: F401
        import rosbags.rosbag2  # noqa: F401
        import rosbags.typesys
    except ImportError as e:
        raise RosSupportMissing(f"reading and writing ROS bags needs rosbags ({e}); "
                                f"pip install 'ogm-infer[ros]'") from None
    import rosbags
    return rosbags


def typestore() -> Any:
    """The ROS 2 message definitions bags are written with (Humble's, the LTS release whose
    standard messages later releases keep)."""
    rosbags = rosbags_modules()
    return rosbags.typesys.get_typestore(rosbags.typesys.Stores.ROS2_HUMBLE)


# --- time and transforms ------------------------------------------------------------------------

def seconds_to_ns(t: float) -> int:
    """Float seconds (KITTI's, the runtime's) to integer nanoseconds. Whole seconds are split off
    first: at 1.3e9 s a float64 holds only about 0.2 us, so ``round(t * 1e9)`` would add
    rounding of its own."""
    whole = math.floor(t)
    return int(whole) * 1_000_000_000 + int(round((t - whole) * 1e9))


def ns_to_seconds(ns: int) -> float:
    whole, frac = divmod(int(ns), 1_000_000_000)
    return whole + frac * 1e-9


def stamp_ns(stamp: Any) -> int:
    """A ``builtin_interfaces/Time`` (ROS 2) or ROS 1 time as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ros_time(ts: Any, ns: int) -> Any:
    Time = ts.types["builtin_interfaces/msg/Time"]
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def header(ts: Any, ns: int, frame_id: str) -> Any:
    Header = ts.types["std_msgs/msg/Header"]
    seq = {"seq": 0} if "seq" in Header.__dataclass_fields__ else {}   # ROS 1's headers count
    return Header(stamp=ros_time(ts, ns), frame_id=frame_id, **seq)


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """``(x, y, z, w)`` of a 3x3 rotation (Shepperd's method: the largest of the four squares
    first, so no branch divides by a small number)."""
    R = np.asarray(R, dtype=np.float64)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    squares = np.array([1 + 2 * R[0, 0] - trace, 1 + 2 * R[1, 1] - trace,
                        1 + 2 * R[2, 2] - trace, 1 + trace])
    k = int(np.argmax(squares))
    s = 2.0 * math.sqrt(squares[k])
    if k == 3:
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    elif k == 0:
        q = [s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif k == 1:
        q = [(R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s]
    q = np.array(q)
    return q / np.linalg.norm(q)


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """4x4 ``T_parent_child`` from a translation and an ``(x, y, z, w)`` quaternion."""
    T = np.eye(4)
    T[:3, :3] = rotation_from_quaternion(quaternion)
    T[:3, 3] = translation
    return T


def transform_stamped(ts: Any, T: np.ndarray, parent: str, child: str, ns: int) -> Any:
    """``geometry_msgs/TransformStamped`` of the 4x4 ``T_parent_child``."""
    Vector3 = ts.types["geometry_msgs/msg/Vector3"]
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]
    q = quaternion_from_rotation(T[:3, :3])
    return ts.types["geometry_msgs/msg/TransformStamped"](
        header=header(ts, ns, parent), child_frame_id=child,
        transform=ts.types["geometry_msgs/msg/Transform"](
            translation=Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            rotation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))))


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    d = float(np.dot(q0, q1))
    if d < 0:                       # the shorter way round
        q1, d = -q1, -d
    if d > 0.9995:                  # nearly equal: linear, then renormalised
        q = q0 + a * (q1 - q0)
    else:
        theta = math.acos(d)
        q = (math.sin((1 - a) * theta) * q0 + math.sin(a * theta) * q1) / math.sin(theta)
    return q / np.linalg.norm(q)


def _frame(name: str) -> str:
    return name.lstrip("/")          # ROS 1 tf frame ids may carry a leading slash


@dataclass
class _Edge:
    """The transform of one frame in its parent: static, or a time series."""

    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    translations: list[np.ndarray] = field(default_factory=list)
    rotations: list[np.ndarray] = field(default_factory=list)
    _sorted: bool = False

    def add(self, ns: int, t: np.ndarray, q: np.ndarray) -> None:
        if self.static:   # a later static transform of the same frame replaces the earlier one
            self.stamps, self.translations, self.rotations = [ns], [t], [q]
        else:
            self.stamps.append(ns)
            self.translations.append(t)
            self.rotations.append(q)
            self._sorted = False

    def at(self, ns: int, max_gap_ns: int) -> np.ndarray | tuple[str, str]:
        """4x4 ``T_parent_child`` at ``ns``, or ``(kind, message)`` saying why there is none."""
        if self.static:
            return matrix(self.translations[0], self.rotations[0])
        if not self._sorted:
            order = np.argsort(np.asarray(self.stamps, dtype=np.int64), kind="stable")
            self.stamps = [self.stamps[i] for i in order]
            self.translations = [self.translations[i] for i in order]
            self.rotations = [self.rotations[i] for i in order]
            self._sorted = True
        stamps = self.stamps
        k = int(np.searchsorted(np.asarray(stamps, dtype=np.int64), ns))
        if k < len(stamps) and stamps[k] == ns:
            return matrix(self.translations[k], self.rotations[k])
        if k == 0 or k == len(stamps):
            return ("outside the time span of the transforms (no extrapolation)",
                    f"no transform at {ns_to_seconds(ns):.6f} s: its transforms cover "
                    f"{ns_to_seconds(stamps[0]):.6f} .. {ns_to_seconds(stamps[-1]):.6f} s")
        gap = stamps[k] - stamps[k - 1]
        if gap > max_gap_ns:
            return (f"in a gap of the transforms longer than {max_gap_ns * 1e-9:.3f} s",
                    f"transforms {gap * 1e-9:.3f} s apart around {ns_to_seconds(ns):.6f} s")
        a = (ns - stamps[k - 1]) / gap
        t = (1 - a) * self.translations[k - 1] + a * self.translations[k]
        return matrix(t, _slerp(self.rotations[k - 1], self.rotations[k], a))


class TransformTree:
    """The frames of a bag's ``tf`` / ``tf_static`` (and odometry) as a tree: each frame has one
    parent; :meth:`lookup` chains transforms through the common ancestor, interpolating each
    dynamic one at the asked time (translation linearly, rotation by slerp)."""

    def __init__(self, max_gap_s: float) -> None:
        self.edges: dict[str, _Edge] = {}
        self.max_gap_ns = int(max_gap_s * 1e9)

    def add(self, parent: str, child: str, ns: int, translation: Any, rotation: Any,
            static: bool, where: str) -> None:
        parent, child = _frame(parent), _frame(child)
        edge = self.edges.get(child)
        if edge is None:
            edge = self.edges[child] = _Edge(parent, static)
        elif edge.parent != parent:
            raise BagError(f"{where}: frame {child!r} has two parents, {edge.parent!r} and "
                           f"{parent!r}; tf needs a tree")
        elif edge.static != static:
            raise BagError(f"{where}: frame {child!r} is both a static and a dynamic child of "
                           f"{parent!r}")
        q = np.array([rotation.x, rotation.y, rotation.z, rotation.w], dtype=np.float64)
        t = np.array([translation.x, translation.y, translation.z], dtype=np.float64)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t)) and np.linalg.norm(q) > 0.5):
            raise BagError(f"{where}: transform {parent!r} -> {child!r} at "
                           f"{ns_to_seconds(ns):.6f} s is not finite or not a rotation")
        edge.add(ns, t, q)

    def frames(self) -> set[str]:
        return set(self.edges) | {e.parent for e in self.edges.values()}

    def _chain(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.edges:
            chain.append(self.edges[chain[-1]].parent)
            if len(chain) > len(self.edges) + 1:
                raise BagError(f"tf frames form a cycle through {frame!r}")
        return chain

    def describe(self) -> str:
        """Every frame with its parent (``parent -> child``), static ones marked."""
        return ", ".join(f"{e.parent} -> {c}{' (static)' if e.static else ''}"
                         for c, e in sorted(self.edges.items())) or "none"

    def lookup(self, target: str, source: str, ns: int) -> np.ndarray:
        """4x4 ``T_target_source`` at ``ns`` (maps points in ``source`` into ``target``), or
        :class:`BagError` naming the frames and the missing link (:class:`NoTransformAt` when
        the frames are connected but not at that time)."""
        target, source = _frame(target), _frame(source)
        for f in (target, source):
            if f not in self.frames():
                raise BagError(f"frame {f!r} is not in the bag's transforms; they hold: "
                               f"{self.describe()}")
        up_s, up_t = self._chain(source), self._chain(target)
        common = next((f for f in up_s if f in up_t), None)
        if common is None:
            raise BagError(f"frames {target!r} and {source!r} are not connected by the bag's "
                           f"transforms: {self.describe()}")

        def to_ancestor(chain: list[str]) -> np.ndarray:
            T = np.eye(4)
            for child in chain[:chain.index(common)]:
                step = self.edges[child].at(ns, self.max_gap_ns)
                if isinstance(step, tuple):
                    raise NoTransformAt(f"{self.edges[child].parent} -> {child}: {step[1]}",
                                        f"no pose: {self.edges[child].parent} -> {child} {step[0]}")
                T = step @ T
            return T

        return np.linalg.inv(to_ancestor(up_t)) @ to_ancestor(up_s)


# --- PointCloud2 --------------------------------------------------------------------------------

def cloud_points(msg: Any) -> np.ndarray:
    """``(N, 4)`` float32 x, y, z, intensity (0 without an intensity field) of a
    ``sensor_msgs/PointCloud2``, fields read by name, offset and datatype, rows by ``row_step``
    (so padding within points and at row ends is skipped). Points with a non-finite coordinate
    are dropped (organised clouds mark missing returns with NaN); a non-finite intensity reads 0."""
    frame = getattr(getattr(msg, "header", None), "frame_id", "?")
    where = f"PointCloud2 in frame {frame!r}"
    fields: dict[str, Any] = {}
    for f in msg.fields:
        if f.name in fields:
            raise PointCloudError(f"{where}: field {f.name!r} appears twice")
        fields[f.name] = f
    layout = ", ".join(f"{f.name}@{f.offset}:{POINTFIELD_TYPES.get(f.datatype, f.datatype)}"
                       for f in msg.fields) or "none"
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise PointCloudError(f"{where} has no {'/'.join(missing)} field; its fields are {layout}")
    width, height = int(msg.width), int(msg.height)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    if point_step <= 0 or row_step < width * point_step:
        raise PointCloudError(f"{where}: point_step {point_step} and row_step {row_step} cannot "
                              f"hold {width} points per row")
    wanted = ["x", "y", "z"] + [n for n in INTENSITY_FIELDS if n in fields][:1]
    endian = ">" if msg.is_bigendian else "<"
    formats = []
    for n in wanted:
        f = fields[n]
        code = POINTFIELD_TYPES.get(int(f.datatype))
        if code is None:
            raise PointCloudError(f"{where}: field {n!r} has unknown datatype {f.datatype}")
        if int(f.offset) < 0 or int(f.offset) + np.dtype(code).itemsize > point_step:
            raise PointCloudError(f"{where}: field {n!r} at offset {f.offset} ({code}) does not "
                                  f"fit in a point of {point_step} bytes")
        formats.append(endian + code)
    data = np.frombuffer(memoryview(msg.data).cast("B"), dtype=np.uint8)
    need = (height - 1) * row_step + width * point_step if height and width else 0
    if data.size < need:
        raise PointCloudError(f"{where}: {data.size} bytes of data, {height} x {width} points "
                              f"need {need}")
    dtype = np.dtype({"names": wanted, "formats": formats,
                      "offsets": [int(fields[n].offset) for n in wanted], "itemsize": point_step})
    if height == 0 or width == 0:
        return np.zeros((0, 4), np.float32)
    if row_step == width * point_step:
        points = data[:height * row_step].view(dtype)
    else:
        rows = np.lib.stride_tricks.as_strided(data, (height, width * point_step), (row_step, 1))
        points = np.ascontiguousarray(rows).reshape(-1).view(dtype)
    out = np.zeros((points.size, 4), np.float32)
    for i, n in enumerate(wanted):
        out[:, i] = points[n]
    keep = np.isfinite(out[:, :3]).all(axis=1)   # float64 beyond float32's range counts too
    out = out[keep]
    out[~np.isfinite(out[:, 3]), 3] = 0.0
    return out


def pointcloud2(ts: Any, points: np.ndarray, ns: int, frame_id: str) -> Any:
    """A dense ``sensor_msgs/PointCloud2`` of ``(N, 4)`` float32 x, y, z, intensity."""
    PointField = ts.types["sensor_msgs/msg/PointField"]
    pts = np.ascontiguousarray(points, dtype="<f4")
    fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
              for i, n in enumerate(("x", "y", "z", "intensity"))]
    return ts.types[POINTCLOUD2](
        header=header(ts, ns, frame_id), height=1, width=len(pts), fields=fields,
        is_bigendian=False, point_step=16, row_step=16 * len(pts),
        data=np.frombuffer(pts.tobytes(), dtype=np.uint8), is_dense=True)


# --- reading a drive from a bag -----------------------------------------------------------------

@dataclass(frozen=True)
class BagTopics(DictConfig):
    """Where a bag keeps a drive. ``None`` topics mean: the bag's only topic of that type."""

    cloud_topic: str | None = None          # sensor_msgs/PointCloud2
    odom_topic: str | None = None           # nav_msgs/Odometry; None: poses from tf
    tf_topic: str = "/tf"
    tf_static_topic: str = "/tf_static"
    odom_frame: str = "odom"                # the fixed frame poses are taken in (REP 105)
    sensor_frame: str | None = None         # None: the clouds' header.frame_id
    ground_frame: str = "base_footprint"    # under the vehicle on the road (REP 120), for the height
    camera_info_topic: str | None = None    # the camera whose view bounds the grids; None: the only one
    max_pose_gap_s: float = 0.5             # longest gap between transforms that is interpolated
    # std_msgs/String with an Ouster unit's metadata JSON; a bag without the topic has none
    lidar_metadata_topic: str = OUSTER_METADATA_TOPIC

    def __post_init__(self) -> None:
        if not self.max_pose_gap_s > 0:
            raise ConfigError(f"max_pose_gap_s must be positive, got {self.max_pose_gap_s}")


def open_reader(path: Path) -> Any:
    """An open ``rosbags`` ``AnyReader`` on a ROS 2 bag folder, an ``.mcap`` / ``.db3`` file or a
    ROS 1 ``.bag``."""
    rosbags = rosbags_modules()
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: bag missing")
    try:
        reader = rosbags.highlevel.AnyReader([path], default_typestore=typestore())
        reader.open()
    except (rosbags.highlevel.AnyReaderError, OSError) as e:
        raise BagError(f"{path}: not a readable ROS bag ({e})") from None
    return reader


def _messages(reader: Any, connections: list[Any], start: int | None = None) -> Iterator[Any]:
    """The messages of ``connections`` in log-time order; none for no connections (rosbags
    reads every topic when given an empty list)."""
    if connections:
        yield from reader.messages(connections=connections, start=start)


def describe_topics(reader: Any) -> str:
    counts: dict[tuple[str, str], int] = {}
    for c in reader.connections:
        counts[(c.topic, c.msgtype)] = counts.get((c.topic, c.msgtype), 0) + c.msgcount
    return "; ".join(f"{t} ({m}, {n} messages)" for (t, m), n in sorted(counts.items())) or "none"


def pick_topic(reader: Any, path: Path, msgtype: str, topic: str | None, flag: str,
               required: bool = True) -> list[Any]:
    """The connections of ``topic`` (which must carry ``msgtype``), or of the bag's only topic of
    that type when ``topic`` is None. Empty when nothing fits and ``required`` is False."""
    of_type = [c for c in reader.connections if c.msgtype == msgtype]
    if topic is not None:
        conns = [c for c in reader.connections if c.topic == topic]
        if conns and all(c.msgtype == msgtype for c in conns):
            return conns
        what = (f"topic {topic!r} carries {conns[0].msgtype}, not {msgtype}" if conns
                else f"no topic {topic!r}")
        if not required and not conns:
            return []
        raise BagError(f"{path}: {what} ({flag}); the bag's topics: {describe_topics(reader)}")
    names = sorted({c.topic for c in of_type})
    if len(names) == 1:
        return of_type
    if not names and not required:
        return []
    what = (f"no {msgtype} topic" if not names
            else f"{len(names)} {msgtype} topics ({', '.join(names)}); choose one with {flag}")
    raise BagError(f"{path}: {what}; the bag's topics: {describe_topics(reader)}")


@dataclass(frozen=True)
class RecordedSetup:
    """What a bag says about its sensor setup: each value with where it came from, or None and
    why not."""

    sensor_height: float | None
    height_source: str
    fov: tuple[float, float] | None
    fov_source: str

    def values(self) -> dict[str, tuple[float, str] | None]:
        return {"sensor_height": None if self.sensor_height is None
                else (self.sensor_height, self.height_source),
                "fov_center_deg": None if self.fov is None else (self.fov[0], self.fov_source),
                "fov_width_deg": None if self.fov is None else (self.fov[1], self.fov_source)}

    def to_dict(self) -> dict[str, Any]:
        return {"sensor_height": self.sensor_height, "height_source": self.height_source,
                "fov_center_deg": None if self.fov is None else self.fov[0],
                "fov_width_deg": None if self.fov is None else self.fov[1],
                "fov_source": self.fov_source}


@dataclass(frozen=True)
class RecordedLidar:
    """The lidar a bag's driver recorded, and where it was read."""

    lidar: LidarSpec
    source: str


class BagDrive:
    """A lidar drive in a ROS bag, read like a :class:`~ogm_datasets.kitti.KittiDrive`.

    Opening reads every transform (and odometry message) and the header of every cloud; clouds
    are read again on demand by :meth:`scan`, cheaply when asked in order (as the segment builder
    and ``ogm-predict`` do). Clouds at times with no pose (before the first transform, after the
    last, or across a gap longer than ``max_pose_gap_s``) are left out and counted in
    :attr:`skipped`. Use as a context manager, or call :meth:`close`."""

    tracklets = None      # a bag carries no KITTI labels

    def __init__(self, path: str | Path, topics: BagTopics = BagTopics(),
                 max_frames: int | None = None) -> None:
        self.path = Path(path)
        self.topics = topics
        self._reader = open_reader(self.path)
        try:
            self._index(max_frames)
        except BaseException:
            self.close()
            raise

    def _index(self, max_frames: int | None) -> None:
        t, r, path = self.topics, self._reader, self.path
        self._cloud_conns = pick_topic(r, path, POINTCLOUD2, t.cloud_topic, "--cloud-topic")
        self.cloud_topic = self._cloud_conns[0].topic
        tf = pick_topic(r, path, TF_MESSAGE, t.tf_topic, "--tf-topic", required=False)
        tf_static = pick_topic(r, path, TF_MESSAGE, t.tf_static_topic, "--tf-static-topic",
                               required=False)
        odom = (pick_topic(r, path, ODOMETRY, t.odom_topic, "--odom-topic")
                if t.odom_topic is not None else [])
        camera_topics = {c.topic for c in r.connections if c.msgtype == CAMERA_INFO}
        # Several cameras and none chosen: the field of view stays unchecked (recorded_setup says so).
        self._camera_conns = (pick_topic(r, path, CAMERA_INFO, t.camera_info_topic,
                                         "--camera-info-topic")
                              if t.camera_info_topic is not None or len(camera_topics) == 1 else [])
        self.tree = TransformTree(t.max_pose_gap_s)
        odom_children: set[str] = set()
        for conn, _log, raw in _messages(r, odom):
            msg = r.deserialize(raw, conn.msgtype)
            odom_children.add(_frame(msg.child_frame_id))
            pose = msg.pose.pose
            self.tree.add(msg.header.frame_id, msg.child_frame_id, stamp_ns(msg.header.stamp),
                          pose.position, pose.orientation, static=False,
                          where=f"{path} {conn.topic}")
        for conn, _log, raw in _messages(r, tf + tf_static):
            for tr in r.deserialize(raw, conn.msgtype).transforms:
                if _frame(tr.child_frame_id) in odom_children:
                    continue   # the odometry topic is the pose source of that frame
                self.tree.add(tr.header.frame_id, tr.child_frame_id, stamp_ns(tr.header.stamp),
                              tr.transform.translation, tr.transform.rotation,
                              static=conn in tf_static, where=f"{path} {conn.topic}")
        self._camera = None
        for conn, _log, raw in _messages(r, self._camera_conns):
            self._camera = r.deserialize(raw, conn.msgtype)
            break
        self.pose_source = (f"odometry {odom[0].topic}" if odom else
                            f"tf {t.tf_topic}" + (f" + {t.tf_static_topic}" if tf_static else ""))
        if not self.tree.edges:
            raise BagError(f"{path}: no transforms on {t.tf_topic} / {t.tf_static_topic}"
                           + ("" if odom else " and no --odom-topic") + "; the bag's topics: "
                           + describe_topics(r))

        scans: list[tuple[int, int]] = []     # (log time, occurrence at that log time)
        stamps: list[int] = []
        frames: list[str] = []
        last_log, occurrence = None, 0
        for conn, log, raw in _messages(r, self._cloud_conns):
            occurrence = occurrence + 1 if log == last_log else 0
            last_log = log
            h = r.deserialize(raw, conn.msgtype).header
            scans.append((log, occurrence))
            stamps.append(stamp_ns(h.stamp))
            frames.append(_frame(h.frame_id))
        if not scans:
            raise BagError(f"{path}: topic {self.cloud_topic} holds no messages")
        self.sensor_frame = _frame(t.sensor_frame) if t.sensor_frame else frames[0]
        if t.sensor_frame is None and len(set(frames)) > 1:
            raise BagError(f"{path}: clouds on {self.cloud_topic} come in frames "
                           f"{sorted(set(frames))}; choose one with --sensor-frame")
        self.odom_frame = _frame(t.odom_frame)
        for name, flag in ((self.odom_frame, "--odom-frame"), (self.sensor_frame, "--sensor-frame")):
            if name not in self.tree.frames():
                raise BagError(f"{path}: frame {name!r} ({flag}) is not in the bag's transforms "
                               f"({self.pose_source}); they hold: {self.tree.describe()}")
        self._scans, poses, kept = [], [], []
        self.skipped: dict[str, int] = {}
        for (log, occ), ns in zip(scans, stamps):
            if max_frames is not None and len(kept) >= max_frames:
                break
            try:
                T = self.tree.lookup(self.odom_frame, self.sensor_frame, ns)
            except NoTransformAt as e:
                self.skipped[e.kind] = self.skipped.get(e.kind, 0) + 1
                continue
            self._scans.append((log, occ))
            poses.append(T)
            kept.append(ns)
        if not kept:
            raise BagError(f"{path}: none of the {len(scans)} clouds on {self.cloud_topic} has a "
                           f"pose of {self.sensor_frame!r} in {self.odom_frame!r} "
                           f"({self.pose_source}): {self.skipped}")
        self.stamps_ns = np.asarray(kept, dtype=np.int64)
        self.timestamps = np.array([ns_to_seconds(n) for n in kept], dtype=np.float64)
        self._poses = np.stack(poses)
        self._cursor: Iterator[Any] | None = None
        self._next = 0
        self._at: tuple[int, int] | None = None

    # --- the KittiDrive interface --------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.path.stem if self.path.is_file() else self.path.name

    @property
    def num_frames(self) -> int:
        return len(self._scans)

    def poses_matrix(self) -> np.ndarray:
        """``(T, 4, 4)`` ``T_odom_sensor`` at each scan's header stamp."""
        return self._poses.copy()

    def poses(self) -> list[Pose2D]:
        return [Pose2D.from_matrix4(T) for T in self._poses]

    def object_boxes(self, i: int) -> list:
        return []

    def scan(self, i: int) -> np.ndarray:
        """``(N, 4)`` float32 points of scan ``i`` in the sensor frame (:func:`cloud_points`)."""
        if not 0 <= i < self.num_frames:
            raise IndexError(f"frame {i} outside 0..{self.num_frames - 1} of {self.path}")
        log, occ = self._scans[i]
        if self._cursor is None or i < self._next:
            self._cursor = _messages(self._reader, self._cloud_conns, start=log)
            self._next = i
            self._at = None
        while True:
            conn, t, raw = next(self._cursor)
            self._at = (t, 0 if self._at is None or self._at[0] != t else self._at[1] + 1)
            if self._at == (log, occ):
                break
        self._next = i + 1
        msg = self._reader.deserialize(raw, conn.msgtype)
        try:
            return cloud_points(msg)
        except PointCloudError as e:
            raise PointCloudError(f"{self.path} {self.cloud_topic} scan {i}: {e}") from None

    # --- sensor setup --------------------------------------------------------------------------
    def recorded_setup(self) -> RecordedSetup:
        """The mounting height and camera field of view the bag records (see the module doc)."""
        t0 = int(self.stamps_ns[0])
        ground = _frame(self.topics.ground_frame)
        height, h_src = None, f"no frame {ground!r} in the bag's transforms (--ground-frame)"
        if ground in self.tree.frames():
            try:
                height = float(self.tree.lookup(ground, self.sensor_frame, t0)[2, 3])
                h_src = f"tf {ground} -> {self.sensor_frame}"
            except BagError as e:
                h_src = f"tf {ground} -> {self.sensor_frame}: {e}"
        fov, f_src = None, "no sensor_msgs/CameraInfo topic (--camera-info-topic)"
        if self._camera is None and not self._camera_conns and self.topics.camera_info_topic is None:
            n = len({c.topic for c in self._reader.connections if c.msgtype == CAMERA_INFO})
            if n > 1:
                f_src = f"{n} CameraInfo topics; choose the one bounding the grids with --camera-info-topic"
        if self._camera is not None:
            cam = self._camera
            topic = self._camera_conns[0].topic
            # ROS 2 names the projection matrix p, ROS 1 P; rectified images use it, not k.
            P = np.asarray(cam.p if hasattr(cam, "p") else cam.P, dtype=np.float64).reshape(-1)
            cam_frame = _frame(cam.header.frame_id)
            if P.size != 12 or not P[0] > 0 or not cam.width > 0:
                f_src = f"{topic}: an uncalibrated camera (no focal length or image width)"
            else:
                try:
                    R = self.tree.lookup(self.sensor_frame, cam_frame, t0)[:3, :3]
                    fov = horizontal_fov(P[0], P[2], float(cam.width), R)
                    f_src = f"{topic} + tf {self.sensor_frame} -> {cam_frame}"
                except BagError as e:
                    f_src = f"{topic}: {e}"
        return RecordedSetup(height, h_src, fov, f_src)

    def recorded_lidar(self) -> RecordedLidar | None:
        """The lidar the bag's Ouster metadata describes (the first message on
        ``topics.lidar_metadata_topic``, a ``std_msgs/String`` of the unit's metadata JSON), or
        None for a bag without that topic (a Velodyne driver's). A topic of another type, no
        message, or metadata that is no JSON or lacks the beam angles or lidar mode is a
        :class:`BagError` naming the topic."""
        topic = self.topics.lidar_metadata_topic
        conns = [c for c in self._reader.connections if c.topic == topic]
        if not conns:
            return None
        where = f"{self.path} {topic}"
        if any(c.msgtype != STRING for c in conns):
            raise BagError(f"{where} carries {conns[0].msgtype}, not the {STRING} of an "
                           "Ouster unit's metadata (--lidar-metadata-topic)")
        for conn, _log, raw in _messages(self._reader, conns):
            text = self._reader.deserialize(raw, conn.msgtype).data
            break
        else:
            raise BagError(f"{where} holds no message")
        fix = "; or name the lidar with --sensor / --sensor-metadata"
        try:
            metadata = json.loads(text)
        except json.JSONDecodeError as e:
            raise BagError(f"{where}: not an Ouster metadata JSON ({e}){fix}") from None
        if not isinstance(metadata, dict):
            raise BagError(f"{where}: not an Ouster metadata JSON object{fix}")
        try:
            lidar = ouster_lidar_spec(metadata)
        except FormatError as e:
            raise BagError(f"{where}: {e}{fix}") from None
        return RecordedLidar(lidar, f"the bag's Ouster metadata ({topic})")

    def close(self) -> None:
        reader, self._reader = getattr(self, "_reader", None), None
        if reader is not None:
            reader.close()

    def __enter__(self) -> "BagDrive":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# --- the sensor setup against the model's -------------------------------------------------------

@dataclass(frozen=True)
class SetupTolerance(DictConfig):
    """How far a recorded setup may differ from the model's and still count as the same."""

    sensor_height: float = 0.1      # m
    fov_deg: float = 1.0            # the dataset builder's tolerance for the camera FOV

    def of(self, name: str) -> float:
        return self.sensor_height if name == "sensor_height" else self.fov_deg


def resolve_setup(model: SensorSetup, recorded: RecordedSetup | None,
                  given: dict[str, float | None], tolerance: SetupTolerance = SetupTolerance(),
                  flags: dict[str, str] | None = None) -> tuple[SensorSetup | None, dict[str, Any]]:
    """The sensor setup to build grids with, and a report of every value and its source.

    Per field the value given on the command line wins, else the bag's. A value within tolerance
    of the model's is the model's. A bag value that differs raises :class:`SetupMismatch` naming
    every such field; a given value that differs is passed on (returned), for the runtime to
    accept if the model's sensor limits allow it. Returns None when the model's own setup
    applies."""
    flags = flags or {n: "--" + n.replace("_", "-") for n in SETUP_FIELDS}
    recorded_values = recorded.values() if recorded is not None else {n: None for n in SETUP_FIELDS}
    chosen, report, mismatches = {}, {}, []
    for name in SETUP_FIELDS:
        ours = float(getattr(model, name))
        value, source = None, "not recorded"
        if recorded is not None and recorded_values[name] is None:
            source = recorded.height_source if name == "sensor_height" else recorded.fov_source
        if recorded_values[name] is not None:
            value, source = recorded_values[name]
        if given.get(name) is not None:
            if value is not None and abs(given[name] - value) > tolerance.of(name):
                source = f"command line (the bag says {value:.3f}: {source})"
            else:
                source = "command line"
            value = float(given[name])
        same = value is None or abs(value - ours) <= tolerance.of(name)
        report[name] = {"value": value, "source": source, "model": ours,
                        "matches_model": None if value is None else same}
        if same:
            chosen[name] = ours
        elif given.get(name) is not None:
            chosen[name] = value
        else:
            mismatches.append(f"{name} {value:.3f} ({source}) vs the model's {ours:.3f}")
            chosen[name] = ours
    if mismatches:
        hint = ", ".join(f"{flags[n]} VALUE" for n in SETUP_FIELDS
                         if any(m.startswith(n + " ") for m in mismatches))
        raise SetupMismatch("the bag was recorded with another sensor setup than the model was "
                            "trained for: " + "; ".join(mismatches) + f". To run it anyway, pass "
                            f"the setup ({hint}): the model's own values if the bag is wrong, or "
                            "the bag's if the model's sensor limits accept them")
    setup = replace(model, **chosen)     # the lidar, extrinsic and crop stay the model's
    return (None if setup == model else setup), report
