"""``import ogm_infer`` and the whole runtime work with torch unimportable.

A subprocess installs a ``sys.meta_path`` finder that refuses torch (and the training-side
packages that need it), imports every ``ogm_infer`` module and runs a predictor on an exported
tiny model end to end, raw scans included.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

from tiny_export import tiny_export

SCRIPT = textwrap.dedent('''
    import importlib, importlib.abc, pkgutil, sys

    BLOCKED = ("torch", "ogm_models", "ogm_export", "onnx", "onnxscript")

    class NoTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"{name} is blocked: the runtime must not import it")
            return None

    sys.meta_path.insert(0, NoTorch())
    import numpy as np
    import ogm_infer
    names = [m.name for m in pkgutil.walk_packages(ogm_infer.__path__, "ogm_infer.")]
    for n in names:
        importlib.import_module(n)
    assert "ogm_infer.predictor" in names and "ogm_infer.exported_model" in names, names

    from ogm_infer.errors import BackendUnavailable
    from ogm_infer.geometry import Pose2D
    from ogm_infer.data.kitti import KittiDrive
    from ogm_infer.exported_model import ExportedModel
    from ogm_infer.predictor import StreamingPredictor

    export_dir, kitti_root = sys.argv[1], sys.argv[2]
    p = StreamingPredictor.from_export_dir(export_dir)
    drive = KittiDrive.open(kitti_root, "2011_09_26", "0013")
    poses = drive.poses()
    for i in range(10):
        r = p.push(drive.scan(i), poses[i], drive.timestamps[i])
    assert r.forecast is not None and r.forecast.probs.shape == (10, 64, 64)
    assert np.isfinite(r.forecast.probs).all()
    try:
        ExportedModel.load(export_dir, backend="torch")
    except BackendUnavailable as e:
        assert "torch" in str(e)
    else:
        raise AssertionError("the torch backend loaded without torch")
    leaked = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
    assert not leaked, leaked
    print("ok", len(names), "modules")
''')


def test_runtime_runs_with_torch_unimportable(tmp_path_factory, kitti_root):
    export_dir = tiny_export(tmp_path_factory, "ed_di", "farneback")
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(export_dir), str(kitti_root)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("ok")
