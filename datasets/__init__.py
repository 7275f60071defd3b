"""Data tooling: the KITTI raw reader and tracklets, the dataset builder (20-frame segments), the
drive simulator, the ROS bag reader (``bags``, ``kitti2bag``), and the ``ogm-prepare`` /
``ogm-render`` CLIs.

Built on the runtime core (``ogm_infer.geometry``, ``scan_to_grid``, ``warp``, ``features``);
the runtime core never imports this package.
"""
