"""Synthetic driving scenes seen by a simulated lidar (KITTI's HDL-64E, or a preset of any mount:
:mod:`.mount`), written as KITTI raw drives.

One drive (:func:`ogm_datasets.sim.drive.simulate_drive`): a road network (:mod:`.roads`) on a
gently undulating terrain (:mod:`.terrain`), static structure along it (:mod:`.scene`), the ego
car's speed and 3-D pose (:mod:`.ego`, :mod:`.longitudinal`), traffic (:mod:`.agents`), a
ray-cast lidar scan per frame (:mod:`.lidar`), and KITTI's files (:mod:`.kitti_writer`) that
:mod:`ogm_datasets.kitti` reads like a real drive. ``ogm-prepare synth`` (:mod:`.cli`) runs it;
``ogm-prepare realism`` (:mod:`.realism`) measures it beside the real sample.
numpy and OpenCV only.
"""

__all__ = ["agents", "cli", "drive", "ego", "kitti_calib", "kitti_writer", "lidar", "longitudinal",
           "mount", "paths", "primitives", "realism", "record", "roads", "scene", "surface",
           "terrain"]
