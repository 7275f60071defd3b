"""The runtime core works with torch unimportable and the tooling subpackages blocked.

A subprocess makes torch, the training and export packages, and ``ogm_datasets`` /
``ogm_evaluation`` unimportable (``sys.modules[name] = None``), imports every runtime-core
module and runs a predictor on an exported tiny model end to end from raw scans (read from the
real sample by this process and handed over as arrays, since the KITTI reader is data tooling).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np

from tiny_export import tiny_export

SCRIPT = textwrap.dedent('''
    import importlib, pkgutil, sys

    BLOCKED = ("torch", "ogm_models", "ogm_export", "onnx", "onnxscript",
               "ogm_datasets", "ogm_evaluation")
    for name in BLOCKED:
        sys.modules[name] = None        # `import name` (and its submodules) raises ImportError
    import numpy as np
    import ogm_infer
    names = [m.name for m in pkgutil.iter_modules(ogm_infer.__path__, "ogm_infer.")]
    for n in names:
        importlib.import_module(n)
    assert "ogm_infer.stream" in names and "ogm_infer.exported_model" in names, names

    from ogm_infer.errors import BackendUnavailable
    from ogm_infer.exported_model import ExportedModel
    from ogm_infer.geometry import Pose2D
    from ogm_infer import StreamingPredictor

    export_dir, scans_file = sys.argv[1], sys.argv[2]
    data = np.load(scans_file)
    p = StreamingPredictor.from_export_dir(export_dir, backend="onnxruntime")
    for i in range(10):
        r = p.push(data[f"scan{i}"], Pose2D.from_array(data["poses"][i]), data["timestamps"][i])
    assert r.forecast is not None and r.forecast.probs.shape == (10, 64, 64)
    assert np.isfinite(r.forecast.probs).all()
    try:
        ExportedModel.load(export_dir, backend="torch")
    except BackendUnavailable as e:
        assert "torch" in str(e)
    else:
        raise AssertionError("the torch backend loaded without torch")
    leaked = sorted(m for m in sys.modules if sys.modules[m] is not None
                    and any(m == b or m.startswith(b + ".") for b in BLOCKED))
    assert not leaked, leaked
    print("ok", len(names), "modules")
''')


def test_runtime_core_runs_without_torch_and_without_the_tooling(tmp_path_factory, kitti_root,
                                                                 tmp_path):
    from ogm_datasets.kitti import KittiDrive

    export_dir = tiny_export(tmp_path_factory, "ed_di", "farneback")
    drive = KittiDrive.open(kitti_root, "2011_09_26", "0013")
    scans = tmp_path / "scans.npz"
    np.savez(scans, poses=np.stack([p.as_array() for p in drive.poses()[:10]]),
             timestamps=drive.timestamps[:10], **{f"scan{i}": drive.scan(i) for i in range(10)})
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(export_dir), str(scans)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("ok")
