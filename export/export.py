"""``ogm-export CHECKPOINT --out DIR``: step modules -> ONNX graphs + metadata + manifest.

Writes one graph per step module (``net.onnx``, or ``diff_learner.onnx`` and ``classifier.onnx``),
every tensor with a dynamic batch axis ``N``, the ``ogm.*`` metadata (see
:mod:`ogm_infer.exported_model`) in each graph's ``metadata_props``, a copy of the checkpoint (for the
runtime's torch backend and parity checks) and ``manifest.json`` with the same metadata and the
files' sha256. Each graph must pass ``onnx.checker`` (full check), strict shape inference and an
onnxruntime load with every optimisation before the directory is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import shutil
import sys
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path

import onnx
import onnxruntime as ort
import torch

from ogm_infer.backends import SessionConfig, session_options
from ogm_infer.export_format import CHECKPOINT, MANIFEST, GraphSpec, ModelMetadata, sha256_file
from ogm_infer.errors import ConfigError, FormatError
from ogm_infer.formulation import ROLLING, Formulation
from ogm_infer.scan_to_grid import SensorLimits
from ogm_models.checkpoint import load_checkpoint, save_checkpoint

from .metadata import ExportError, build_metadata
from .wrappers import step_wrappers

OPSET = 18
# A batch of 1 lets the exporter specialise the batch axis to a constant; 2 keeps it symbolic.
EXAMPLE_BATCH = 2


def example_inputs(g: GraphSpec, md: ModelMetadata, batch: int = EXAMPLE_BATCH) -> tuple[torch.Tensor, ...]:
    h, w = md.grid_spec.shape
    gen = torch.Generator().manual_seed(0)
    shapes = {"grid": (1, h, w), "features": (2, h, w), "compensation": (1, h, w)}
    shapes.update(zip(g.state_names, g.state_shapes))
    return tuple(torch.rand((batch, *shapes[n]), generator=gen) for n in g.inputs)


def _batch_axes(module: torch.nn.Module, n_args: int, batch) -> tuple:
    """``dynamic_shapes`` shaped like ``forward``'s signature (a ``*state`` parameter takes a
    nested tuple), axis 0 of every tensor being ``batch``."""
    spec: list = []
    for p in inspect.signature(module.forward).parameters.values():
        if p.kind is inspect.Parameter.VAR_POSITIONAL:
            if n_args > len(spec):  # torch.export drops an empty *state from the inputs
                spec.append(tuple({0: batch} for _ in range(n_args - len(spec))))
            break
        spec.append({0: batch})
    return tuple(spec)


def export_graph(module: torch.nn.Module, g: GraphSpec, md: ModelMetadata, path: Path) -> None:
    args = example_inputs(g, md)
    batch = torch.export.Dim("N", min=1, max=4096)
    # dynamo=True: the torch.export path, the default and the maintained exporter since torch 2.9
    # (the TorchScript path is deprecated). It gives every output a fully static shape apart from
    # N, where the TorchScript path leaves symbolic channel dims on the state outputs, and its
    # dynamic_shapes fail loudly when the batch axis gets specialised instead of silently freezing it.
    with torch.no_grad(), warnings.catch_warnings():
        # The exporter's own deprecation chatter (pytree, axis renaming) says nothing about the model.
        warnings.filterwarnings("ignore", category=FutureWarning)
        warnings.filterwarnings("ignore", message=".*axis name.*")
        torch.onnx.export(module, args, str(path), input_names=list(g.inputs),
                          output_names=list(g.outputs), opset_version=OPSET, dynamo=True,
                          dynamic_shapes=_batch_axes(module, len(args), batch), external_data=False,
                          verbose=False)
    set_metadata(path, md, g.name)
    check_graph(path, g)


def check_graph(path: Path, g: GraphSpec) -> None:
    """onnx.checker, strict shape inference, a dynamic N on every tensor, an onnxruntime load."""
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto, full_check=True)
    onnx.shape_inference.infer_shapes(proto, check_type=True, strict_mode=True, data_prop=True)
    names_in = [i.name for i in proto.graph.input]
    names_out = [o.name for o in proto.graph.output]
    if names_in != list(g.inputs) or names_out != list(g.outputs):
        raise ExportError(f"{path}: graph tensors {names_in} -> {names_out}, expected "
                          f"{list(g.inputs)} -> {list(g.outputs)}")
    for v in list(proto.graph.input) + list(proto.graph.output):
        dim0 = v.type.tensor_type.shape.dim[0]
        if dim0.dim_param == "" or dim0.HasField("dim_value"):
            raise ExportError(f"{path}: tensor {v.name} has a fixed batch axis ({dim0})")
    ort.InferenceSession(str(path), sess_options=session_options(SessionConfig(warmup=False)),
                         providers=["CPUExecutionProvider"])


def write_export_dir(out: Path, md: ModelMetadata, fill, provenance: dict, exporter: dict) -> Path:
    """Write an export directory atomically: ``fill(tmp)`` writes the files, then the manifest
    (metadata, sha256 of every file, provenance) is added and the folder renamed into place, so a
    failed export never leaves a half directory behind."""
    if out.exists() and any(out.iterdir()) and not (out / MANIFEST).is_file():
        raise ExportError(f"{out}: exists and is not an earlier export; refusing to overwrite it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}."))
    tmp.chmod(0o755)  # mkdtemp makes it private; an export is meant to be shared
    try:
        fill(tmp)
        files = sorted(p.name for p in tmp.iterdir())
        manifest = {"metadata": md.to_dict(), "files": {f: sha256_file(tmp / f) for f in files},
                    "provenance": provenance, "exporter": exporter}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return out


def set_metadata(path: Path, md: ModelMetadata, graph: str) -> None:
    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    for k, v in md.to_props(graph).items():
        proto.metadata_props.add(key=k, value=v)
    onnx.save(proto, str(path))


def relabel_formulation(src: str | Path, out: str | Path, formulation: Formulation) -> Path:
    """A copy of export ``src`` whose metadata records ``formulation``, the graphs unchanged (a
    step does not depend on how its state was carried in training). For measurements and tests
    that run one set of weights under both formulations (e.g. the segment-trained default model
    in streaming mode, to see what an untrained-for carry does); a model trained in one
    formulation and labelled with another runs out of its distribution."""
    src, out = Path(src), Path(out)
    manifest = json.loads((src / MANIFEST).read_text())
    md = dataclasses.replace(ModelMetadata.from_dict(manifest["metadata"]), formulation=formulation)

    def fill(tmp: Path) -> None:
        for name in manifest["files"]:
            shutil.copyfile(src / name, tmp / name)
        for g in md.graphs:
            set_metadata(tmp / g.file, md, g.name)

    provenance = {**manifest.get("provenance", {}), "relabelled_from": str(src),
                  "formulation_was": manifest["metadata"].get("formulation")}
    return write_export_dir(out, md, fill, provenance, manifest.get("exporter", {}))


def with_rolling(formulation: Formulation, reanchor_deg: float | None = None,
                 max_age: int | None = None, reanchor_lag: int | None = None) -> Formulation:
    """``formulation`` with its rolling frame re-anchored sooner: at ``reanchor_deg`` of heading
    drift, after ``max_age`` scans, the new frame answering ``reanchor_lag`` scans after its
    trigger (None: the trained value).

    Each may only be lowered after training. A lower one re-anchors sooner or switches sooner, so
    the answering state has observed fewer scans and its frame lies nearer the sensor's heading,
    all within what training's streams held: each stream's first frame starts from zero state
    and answers from ``tau_i`` observed scans, and frames drifted up to the trained threshold. The
    model's output depends on how many scans its state has observed (docs/EXPERIMENTS.md, "the
    state's length"), so a shorter-lived frame brings streaming nearer exact mode, at a
    re-anchor's ``tau_i + reanchor_lag`` steps more often. The lattice stays the trained one:
    it decides what a step is fed."""
    if formulation.kind != ROLLING:
        raise ExportError(f"a re-anchor rule needs the rolling formulation; this model was "
                          f"trained in the {formulation.kind!r} one")
    trained = formulation.rolling
    if reanchor_deg is not None and reanchor_deg > trained.reanchor_deg:
        raise ExportError(f"re-anchor threshold {reanchor_deg} degrees is above the trained "
                          f"{trained.reanchor_deg}: the frames would drift further than "
                          f"training's streams did")
    if max_age is not None and trained.max_age is not None and max_age > trained.max_age:
        raise ExportError(f"max_age {max_age} is above the trained {trained.max_age}: the state "
                          f"would run longer than training's did")
    if reanchor_lag is not None and reanchor_lag > trained.reanchor_lag:
        raise ExportError(f"reanchor_lag {reanchor_lag} is above the trained "
                          f"{trained.reanchor_lag}: a new frame would observe more scans before "
                          f"it answers than training's did")
    changes = {k: v for k, v in (("reanchor_deg", reanchor_deg), ("max_age", max_age),
                                 ("reanchor_lag", reanchor_lag)) if v is not None}
    if reanchor_deg is not None:
        changes["reanchor_deg"] = float(reanchor_deg)
    try:
        rolling = dataclasses.replace(trained, **changes)
    except ConfigError as e:
        raise ExportError(str(e)) from None
    return dataclasses.replace(formulation, rolling=rolling)


def with_streaming_offset(md: ModelMetadata, fit: dict) -> ModelMetadata:
    """``md`` with the streaming offset of an ``ogm-calibrate streaming`` report ``fit``."""
    if md.formulation.kind != ROLLING:
        raise ExportError(f"a streaming offset needs the rolling formulation; this model was "
                          f"trained in the {md.formulation.kind!r} one")
    try:
        rolling = dataclasses.replace(md.formulation.rolling, streaming_offset=fit["offset"])
        return dataclasses.replace(md, formulation=dataclasses.replace(md.formulation,
                                                                       rolling=rolling))
    except (KeyError, TypeError) as e:
        raise ExportError(f"not an ogm-calibrate streaming report: {e!r}") from None
    except (ConfigError, FormatError) as e:
        raise ExportError(str(e)) from None


def export_checkpoint(checkpoint: str | Path, out: str | Path, dataset: Path | None = None,
                      dt: float | None = None, copy_checkpoint: bool = True,
                      sensor_limits: SensorLimits | None = None,
                      limits_from: Sequence[Path] = (),
                      reanchor_deg: float | None = None, max_age: int | None = None,
                      reanchor_lag: int | None = None,
                      streaming_offset: dict | None = None) -> Path:
    """Export ``checkpoint`` into the directory ``out`` (replaced if it is an earlier export);
    ``limits_from``: datasets whose sensor setups the limits span (instead of ``sensor_limits``);
    ``reanchor_deg``, ``max_age``, ``reanchor_lag``: the rolling frame's re-anchor rule in place
    of the trained one, each lower only (:func:`with_rolling`; the provenance keeps the trained
    formulation); ``streaming_offset``: an ``ogm-calibrate streaming`` report, whose offsets
    streaming adds to its output (kept in the provenance)."""
    checkpoint, out = Path(checkpoint), Path(out)
    ckpt = load_checkpoint(checkpoint)
    md, provenance = build_metadata(ckpt, str(checkpoint), dataset, dt, sensor_limits, limits_from)
    if (reanchor_deg, max_age, reanchor_lag) != (None, None, None):
        provenance["formulation_trained"] = md.formulation.to_dict()
        md = dataclasses.replace(md, formulation=with_rolling(md.formulation, reanchor_deg,
                                                              max_age, reanchor_lag))
    if streaming_offset is not None:
        md = with_streaming_offset(md, streaming_offset)
        provenance["streaming_offset_fit"] = streaming_offset
    wrappers = step_wrappers(ckpt.model)

    def fill(tmp: Path) -> None:
        for g in md.graphs:
            export_graph(wrappers[g.name], g, md, tmp / g.file)
        if copy_checkpoint and md.sensor_limits is None:
            shutil.copyfile(checkpoint, tmp / CHECKPOINT)
        elif copy_checkpoint:
            # ogm-eval reads a checkpoint's limits from its metadata: the copy beside the graphs
            # carries the ones they record, so that it accepts the setups the runtime accepts.
            save_checkpoint(tmp / CHECKPOINT, ckpt.model, step=ckpt.step,
                            metadata={**ckpt.metadata,
                                      "sensor_limits": md.sensor_limits.to_dict()})

    exporter = {"torch": torch.__version__, "onnx": onnx.__version__,
                "onnxruntime": ort.__version__, "opset": OPSET, "dynamo": True,
                "example_batch": EXAMPLE_BATCH}
    return write_export_dir(out, md, fill, provenance, exporter)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ogm-export", description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--out", type=Path, required=True, help="export directory to write")
    ap.add_argument("--dataset", type=Path, default=None,
                    help="dataset folder (or manifest.json) the model was trained on, for "
                         "checkpoints that do not record their preprocessing")
    ap.add_argument("--dt", type=float, default=None, help="scan period in seconds (default: "
                    "from the checkpoint or dataset, else 0.1)")
    ap.add_argument("--no-checkpoint", action="store_true",
                    help="do not copy the checkpoint (the torch backend then cannot run)")
    ap.add_argument("--sensor-limits", type=Path, metavar="JSON",
                    help="SensorLimits as JSON ({\"sensor_height\": [lo, hi], \"fov_center_deg\": "
                         "[lo, hi], \"fov_width_deg\": [lo, hi]}, optionally \"beams\", "
                         "\"vertical_fov_deg\", \"horizontal_fov_deg\", \"tilt_deg\" ranges and "
                         "\"camera_crop\": [true]): other sensor setups this model may run with "
                         "(default: only the one it was trained for)")
    ap.add_argument("--sensor-limits-from", type=Path, action="append", default=[],
                    metavar="DATASET",
                    help="instead of --sensor-limits: the limits spanning the model's own setup "
                         "and the sensor_setups a dataset's manifest.json records (repeatable); "
                         "what only simulated datasets reach is marked simulated_only")
    ap.add_argument("--reanchor-deg", type=float, metavar="DEG",
                    help="rolling formulation: re-anchor the frame at this heading drift, in "
                         "place of the threshold trained with (a lower one only; the provenance "
                         "keeps the trained one; docs/TRAINING.md, the re-anchor threshold)")
    ap.add_argument("--max-age", type=int, metavar="SCANS",
                    help="rolling formulation: re-anchor after this many scans, at most the "
                         "trained age bound (a shorter-lived state answers nearer exact mode)")
    ap.add_argument("--reanchor-lag", type=int, metavar="SCANS",
                    help="rolling formulation: the new frame answers this many scans after its "
                         "trigger, at most the trained lag (the re-anchor then has less idle "
                         "time to run in)")
    ap.add_argument("--streaming-offset", type=Path, metavar="JSON",
                    help="rolling formulation: the offsets ogm-calibrate streaming fitted on "
                         "validation drives, which streaming adds to its output so that its "
                         "decision is exact mode's operating point")
    a = ap.parse_args(argv)
    try:
        limits = None
        offset = None
        if a.streaming_offset is not None:
            try:
                offset = json.loads(a.streaming_offset.read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise ExportError(f"{a.streaming_offset}: cannot read the streaming offset: "
                                  f"{e}") from None
        if a.sensor_limits is not None:
            if a.sensor_limits_from:
                raise ExportError("--sensor-limits and --sensor-limits-from both give the "
                                  "sensor limits: give one")
            try:
                limits = SensorLimits.from_dict(json.loads(a.sensor_limits.read_text()))
            except (OSError, json.JSONDecodeError) as e:
                raise ExportError(f"{a.sensor_limits}: cannot read the sensor limits: {e}") from None
        out = export_checkpoint(a.checkpoint, a.out, a.dataset, a.dt, not a.no_checkpoint, limits,
                                a.sensor_limits_from, a.reanchor_deg, a.max_age, a.reanchor_lag,
                                offset)
    except (ExportError, ValueError) as e:
        print(f"ogm-export: error: {e}", file=sys.stderr)
        return 2
    md = ModelMetadata.from_dict(json.loads((out / MANIFEST).read_text())["metadata"])
    print(f"exported {md.model_kind}/{md.features} ({', '.join(g.file for g in md.graphs)}) "
          f"to {out}")
    if md.sensor_limits is not None:
        limits = md.sensor_limits.to_dict()
        marked = limits.pop("simulated_only", [])
        print(f"sensor limits: {json.dumps(limits)}"
              + (f"; validated only in simulation: {', '.join(marked)}" if marked else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
