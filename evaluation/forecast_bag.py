"""Forecasts as a ROS 2 bag (MCAP) that Foxglove or RViz draws over the drive, no ROS needed.

Topics (prefix from :class:`ForecastBagConfig`, default ``/ogm``):

* ``/tf``: ``odom -> <sensor frame>`` at every scan, the pose the stream was given;
* ``/ogm/input_grid``: each scan's grid (``nav_msgs/OccupancyGrid``: 100 occupied, 0 free,
  -1 unseen), stamped with the scan's time;
* ``/ogm/forecast/step_01`` .. ``step_<tau_p>``: one ``nav_msgs/OccupancyGrid`` per horizon,
  ``round(100 p)`` of the returned probabilities (calibrated when the model carries a
  calibration), -1 where no observed grid had evidence; stamped with its forecast time
  ``t0 + k dt``;
* ``/ogm/forecast/image/compressed``: the forecast strip (``sensor_msgs/CompressedImage``, PNG;
  the last observed grid and every step's probabilities, the project's forecast pictures).

Every grid is published in the odometry frame with its origin carried by the pose at its t0
(:meth:`ogm_infer.geometry.GridSpec.ros_map_metadata`), at road height (the sensor's height in
odom less its mounting height). Messages are logged at the time they exist: a forecast at t0,
when it was made, so a player shows at each moment the latest forecast for each horizon.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ogm_infer.config_dict import DictConfig
from ogm_infer.errors import ConfigError
from ogm_datasets.bags import (COMPRESSED_IMAGE, OCCUPANCY_GRID, TF_MESSAGE, BagError, header,
                         open_reader, ros_time, rosbags_modules, seconds_to_ns, stamp_ns,
                         transform_stamped, typestore)
from ogm_datasets.kitti2bag import KittiBagConfig
from ogm_infer.geometry import GridSpec, Pose2D, to_ros_occupancy
from ogm_infer.stream import Forecast
from ogm_infer.scan_to_grid import GridFrame
from ogm_datasets.images import label, observed_image, probability_image
from .forecast_images import ForecastPicture, montage_image


@dataclass(frozen=True)
class ForecastBagConfig(DictConfig):
    """Names and frames of the forecast bag."""

    topic_prefix: str = "/ogm"
    tf_topic: str = "/tf"
    # A KITTI folder's or simulated drive's frames, named as kitti2bag names them; a bag's own
    # frames replace them.
    odom_frame: str = KittiBagConfig.odom_frame
    sensor_frame: str = KittiBagConfig.sensor_frame
    image_scale: int | None = None      # pixels per cell of the strip; None: about 192 px a panel

    def __post_init__(self) -> None:
        if not self.topic_prefix.startswith("/") or self.topic_prefix.endswith("/"):
            raise ConfigError(f"topic_prefix must start and not end with '/', got {self.topic_prefix!r}")
        if self.image_scale is not None and self.image_scale < 1:
            raise ConfigError(f"image_scale must be at least 1, got {self.image_scale}")

    def input_topic(self) -> str:
        return f"{self.topic_prefix}/input_grid"

    def forecast_topic(self, step: int) -> str:
        return f"{self.topic_prefix}/forecast/step_{step:02d}"

    def image_topic(self) -> str:
        return f"{self.topic_prefix}/forecast/image/compressed"


def prepare_bag_path(path: Path) -> None:
    """Make room for a new bag at ``path``: an earlier rosbag2 folder there (``metadata.yaml``
    and its ``.mcap`` / ``.db3`` files only) is removed; anything else there is refused."""
    if not path.exists():
        return
    names = {p.name for p in path.iterdir()} if path.is_dir() else None
    if names is not None and "metadata.yaml" in names and all(
            n == "metadata.yaml" or n.endswith((".mcap", ".db3")) for n in names):
        shutil.rmtree(path)
        return
    raise BagError(f"{path}: exists and is not an earlier forecast bag; refusing to replace it")


class ForecastBagWriter:
    """Writes scans and forecasts of one drive in time order (see the module docstring)."""

    def __init__(self, path: Path, spec: GridSpec, tau_p: int, sensor_height: float,
                 config: ForecastBagConfig = ForecastBagConfig()) -> None:
        rosbags = rosbags_modules()
        self.path, self.spec, self.config = Path(path), spec, config
        self.tau_p = tau_p
        self.sensor_height = sensor_height
        self._ts = ts = typestore()
        prepare_bag_path(self.path)
        self._writer = rosbags.rosbag2.Writer(self.path, version=9,
                                              storage_plugin=rosbags.rosbag2.StoragePlugin.MCAP)
        # zstd chunks, which MCAP readers (Foxglove, mcap) decompress themselves: grids are
        # mostly -1 and 0 and shrink many times over.
        self._writer.set_compression(rosbags.rosbag2.CompressionMode.STORAGE,
                                     rosbags.rosbag2.CompressionFormat.ZSTD)
        self._writer.open()
        c = config
        topics = [(c.tf_topic, TF_MESSAGE), (c.input_topic(), OCCUPANCY_GRID)]
        topics += [(c.forecast_topic(k + 1), OCCUPANCY_GRID) for k in range(tau_p)]
        topics += [(c.image_topic(), COMPRESSED_IMAGE)]
        self._conns = {t: self._writer.add_connection(t, m, typestore=ts) for t, m in topics}
        self.counts = {t: 0 for t, _ in topics}

    def _write(self, topic: str, msg: Any, log_ns: int) -> None:
        self._writer.write(self._conns[topic], log_ns, self._ts.serialize_cdr(msg, msg.__msgtype__))
        self.counts[topic] += 1

    def _grid(self, ros: np.ndarray, ns: int, pose: Pose2D, road_z: float) -> Any:
        # A forecast is stamped with the time it predicts, and tf draws a message at its stamp:
        # in the sensor frame, a grid for t0 + 1 s would be drawn around where the car is at
        # t0 + 1 s, metres from where it was predicted. In the odometry frame, with the origin
        # carried by the t0 pose, it stays where the cells are.
        g = self._ts.types
        info = self.spec.ros_map_metadata(pose, road_z)
        o = info["origin"]
        return g[OCCUPANCY_GRID](
            header=header(self._ts, ns, self.config.odom_frame),
            info=g["nav_msgs/msg/MapMetaData"](
                map_load_time=ros_time(self._ts, ns), resolution=float(info["resolution"]),
                width=int(info["width"]), height=int(info["height"]),
                origin=g["geometry_msgs/msg/Pose"](
                    position=g["geometry_msgs/msg/Point"](**o["position"]),
                    orientation=g["geometry_msgs/msg/Quaternion"](**o["orientation"]))),
            data=np.ascontiguousarray(ros, dtype=np.int8).reshape(-1))

    def scan(self, timestamp: float, T_odom_sensor: np.ndarray, frame: GridFrame) -> None:
        """One scan: its pose on ``/tf`` and its grid, in the odometry frame at its pose."""
        ns = seconds_to_ns(timestamp)
        c = self.config
        self._write(c.tf_topic, self._ts.types[TF_MESSAGE](transforms=[
            transform_stamped(self._ts, T_odom_sensor, c.odom_frame, c.sensor_frame, ns)]), ns)
        ros = to_ros_occupancy(frame.input_grid(), ~frame.visible, self.spec)
        self._write(c.input_topic(), self._grid(ros, ns, Pose2D.from_matrix4(T_odom_sensor),
                                                self._road_z(T_odom_sensor)), ns)

    def forecast(self, fc: Forecast, T_odom_sensor: np.ndarray, observed: GridFrame) -> None:
        """One forecast made at ``fc.t0_timestamp``: a grid per horizon and the strip picture.
        ``T_odom_sensor`` is the t0 scan's full pose (for the road height); the grids' origin
        comes from ``fc.t0_pose``, the pose the stream predicted in."""
        if fc.probs.shape[0] != self.tau_p:
            raise ValueError(f"a forecast of {fc.probs.shape[0]} steps for a bag of {self.tau_p}")
        t0 = seconds_to_ns(fc.t0_timestamp)
        road_z = self._road_z(T_odom_sensor)
        for k, ros in enumerate(fc.ros_occupancy()):
            self._write(self.config.forecast_topic(k + 1),
                        self._grid(ros, seconds_to_ns(float(fc.timestamps[k])), fc.t0_pose, road_z),
                        t0)
        strip = montage_image(ForecastPicture(probs=fc.probs, no_evidence=fc.no_evidence,
                                              observed=observed.input_grid()),
                              self.config.image_scale)
        ok, png = cv2.imencode(".png", cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
        if not ok:
            raise BagError(f"{self.path}: could not encode the forecast picture")
        self._write(self.config.image_topic(), self._ts.types[COMPRESSED_IMAGE](
            header=header(self._ts, t0, self.config.sensor_frame), format="png",
            data=np.frombuffer(png.tobytes(), dtype=np.uint8)), t0)

    def _road_z(self, T_odom_sensor: np.ndarray) -> float:
        return float(T_odom_sensor[2, 3]) - self.sensor_height

    def close(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.close()

    def __enter__(self) -> "ForecastBagWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _read_topics(bag: Path, wanted: Any) -> dict[str, list[tuple[int, Any]]]:
    """``{topic: [(log time, message), ...]}`` of the topics for which ``wanted(topic)`` holds."""
    reader = open_reader(bag)
    try:
        conns = [c for c in reader.connections if wanted(c.topic)]
        out: dict[str, list[tuple[int, Any]]] = {c.topic: [] for c in conns}
        for conn, log, raw in (reader.messages(connections=conns) if conns else ()):
            out[conn.topic].append((log, reader.deserialize(raw, conn.msgtype)))
    finally:
        reader.close()
    return out


# Off-grid canvas: neither the white of occupied cells nor the grey of unseen ones.
CANVAS = (236, 230, 214)


def _placed(grid: Any, rgb: np.ndarray, to_pixel: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """An OccupancyGrid's cell colours drawn where its origin puts them on a canvas whose
    ``to_pixel`` maps fixed-frame metres to pixels (nearest cell)."""
    o, res = grid.info.origin, grid.info.resolution
    yaw = 2.0 * np.arctan2(o.orientation.z, o.orientation.w)
    c, s = np.cos(yaw), np.sin(yaw)
    # map cell (col, row) -> fixed frame: origin + R(yaw) ((col + 0.5) res, (row + 0.5) res)
    cell_to_world = np.array([[c * res, -s * res, o.position.x + 0.5 * res * (c - s)],
                              [s * res, c * res, o.position.y + 0.5 * res * (s + c)],
                              [0.0, 0.0, 1.0]])
    M = (to_pixel @ cell_to_world)[:2]
    return cv2.warpAffine(rgb, M, size, flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=CANVAS)


def top_view(bag: Path, config: ForecastBagConfig = ForecastBagConfig(), forecast: int | None = None,
             step: int | None = None, scale: int | None = None) -> np.ndarray:
    """A forecast bag seen from above in its fixed frame, from its messages alone (what a viewer
    such as Foxglove draws): left, the forecast made at one t0 for ``step`` (default the last)
    steps ahead, grey levels of its probabilities, no-evidence cells tinted blue; right, the grid
    the car observed at that time (occupied white, free black, unseen grey). Both are placed by
    their own origins; the car's path from ``/tf`` is drawn in yellow, with its position at t0
    (hollow) and at the forecast's time (filled). ``forecast`` indexes the forecasts (default:
    the middle one of those whose time the bag observed); ``scale`` is pixels per cell (default:
    panels at least 320 pixels wide)."""
    prefix = config.forecast_topic(0)[:-2]
    got = _read_topics(bag, lambda t: t in (config.tf_topic, config.input_topic())
                       or t.startswith(prefix))
    steps = sum(1 for t in got if t.startswith(prefix))
    if not steps or config.input_topic() not in got or config.tf_topic not in got:
        raise BagError(f"{bag}: not an ogm-predict forecast bag (topics {sorted(got)})")
    step = steps if step is None else step
    if not 1 <= step <= steps:
        raise BagError(f"{bag}: step {step} outside the bag's 1..{steps}")
    forecasts = got[config.forecast_topic(step)]
    seen_until = got[config.input_topic()][-1][0]
    covered = [k for k, (_t, g) in enumerate(forecasts) if stamp_ns(g.header.stamp) <= seen_until]
    i = (covered[len(covered) // 2] if covered else len(forecasts) // 2) if forecast is None else forecast
    if not -len(forecasts) <= i < len(forecasts):
        raise BagError(f"{bag}: forecast {i} outside the bag's {len(forecasts)}")
    t0, fc = forecasts[i]
    target = stamp_ns(fc.header.stamp)
    observed_at, observed = min(got[config.input_topic()], key=lambda m: abs(m[0] - target))
    path = np.array([[tr.transform.translation.x, tr.transform.translation.y]
                     for _log, msg in got[config.tf_topic] for tr in msg.transforms
                     if t0 <= stamp_ns(tr.header.stamp) <= max(target, observed_at)])

    def corners(g: Any) -> np.ndarray:
        o, res = g.info.origin, g.info.resolution
        yaw = 2.0 * np.arctan2(o.orientation.z, o.orientation.w)
        R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        box = np.array([[0, 0], [g.info.width, 0], [0, g.info.height],
                        [g.info.width, g.info.height]]) * res
        return box @ R.T + [o.position.x, o.position.y]

    pts = np.concatenate([corners(fc), corners(observed), path])
    lo, hi = pts.min(0) - 2.0, pts.max(0) + 2.0
    cells = max(fc.info.width, fc.info.height)
    scale = scale or max(1, int(np.ceil(320 / cells)))
    res = float(fc.info.resolution) / scale          # metres per pixel
    size = (int(np.ceil((hi[0] - lo[0]) / res)), int(np.ceil((hi[1] - lo[1]) / res)))
    # fixed-frame metres -> pixels, x to the right and y up (the frame seen from above)
    to_pixel = np.array([[1 / res, 0, -lo[0] / res - 0.5], [0, -1 / res, hi[1] / res - 0.5],
                         [0, 0, 1]])

    def values(g: Any) -> np.ndarray:
        return np.asarray(g.data, dtype=np.int16).reshape(g.info.height, g.info.width)

    v = values(fc)
    left = _placed(fc, probability_image(np.clip(v, 0, 100) / 100.0, v < 0), to_pixel, size)
    v = values(observed)
    right = _placed(observed, observed_image(v == 100, v >= 0), to_pixel, size)
    px = np.rint((to_pixel[:2, :2] @ path.T).T + to_pixel[:2, 2]).astype(np.int32)
    horizon = (target - t0) * 1e-9
    for img, text in ((left, f"forecast made at t0 for t0 + {horizon:.1f} s"),
                      (right, f"observed at t0 + {(observed_at - t0) * 1e-9:.1f} s")):
        cv2.polylines(img, [px], False, (255, 200, 0), 2, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in px[0]), 5, (255, 200, 0), 2, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in px[-1]), 5, (255, 200, 0), -1, cv2.LINE_AA)
        label(img, text)
    gap = np.full((size[1], 6, 3), 255, np.uint8)   # white between the panels
    return np.concatenate([left, gap, right], axis=1)


def read_strip(bag: Path, index: int = -1) -> tuple[float, np.ndarray]:
    """``(t0 seconds, RGB image)`` of the ``index``-th forecast strip in a forecast bag."""
    reader = open_reader(bag)
    try:
        conns = [c for c in reader.connections if c.msgtype == COMPRESSED_IMAGE]
        if not conns:
            raise BagError(f"{bag}: no {COMPRESSED_IMAGE} topic")
        msgs = [raw for _c, _t, raw in reader.messages(connections=conns)]
        if not msgs:
            raise BagError(f"{bag}: no forecast pictures")
        msg = reader.deserialize(msgs[index], COMPRESSED_IMAGE)
    finally:
        reader.close()
    bgr = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    return stamp_ns(msg.header.stamp) * 1e-9, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
