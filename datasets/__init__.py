"""Data tooling: turn recorded or simulated drives into the datasets the training side reads.

Built on the runtime core (``ogm_infer.geometry``, ``scan_to_grid``, ``warp``, ``features``);
the runtime core never imports this package. Importing the package loads none of its modules.

What callers use, by module:

* :mod:`.kitti`: ``KittiDrive`` (a KITTI raw drive: scans, poses, timestamps), ``find_drives``,
  ``SensorGeometry``, ``KittiFormatError``;
* :mod:`.tracklets`: ``parse_tracklets``, ``boxes_at_frame``, ``boxes_to_mask``;
* :mod:`.segments`: ``build_dataset``, ``build_segment``, ``read_segment``,
  ``read_dataset_manifest``, ``DatasetError`` (20-frame segments, ``ogm-prepare kitti``);
* :mod:`.streams`: ``build_stream``, ``read_stream`` (whole-drive streams in the rolling frame,
  ``ogm-prepare streams``);
* :mod:`.bags`: ``BagDrive`` (ROS 1/2 bags as drives; the [ros] extra), ``BagError``;
* :mod:`.kitti2bag`: ``write_kitti_bag`` (``ogm-prepare kitti2bag``);
* :mod:`.drive_setup`: ``drive_sensor_setup`` (the sensor setup a drive records: a simulated
  mount, a thinned drive), ``thinned_lidar``;
* :mod:`.thin`: ``thin_drive``, ``laser_rings`` (KITTI drives thinned by laser ring,
  ``ogm-prepare thin``);
* :mod:`.sim`: the drive simulator (``ogm-prepare synth``);
* :mod:`.images`: grids and forecasts as pictures;
* :mod:`.prepare`, :mod:`.render`: the ``ogm-prepare`` and ``ogm-render`` commands (``main``);
  :mod:`.prepare_args`, what ``ogm-prepare``'s subcommands share; :mod:`.files`,
  ``write_text_whole`` (manifests and calibration files written whole).
"""

__all__ = ["bags", "drive_setup", "files", "images", "kitti", "kitti2bag", "prepare",
           "prepare_args", "render", "segments", "sim", "streams", "thin", "tracklets"]
