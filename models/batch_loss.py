"""The training cost of a batch, and the validation loss: segments (the rollout over frames
2..T) and streams (the TBPTT streaming rollout, each truncated chunk's share of the gradient
accumulated as the rollout goes)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor
from torch.utils.data import DataLoader

from .dataset import DatasetInfo, StreamDatasetInfo
from .distributed import DistInfo
from .losses import LossConfig, LossTerms, ogm_loss
from .nets import OGMNet
from .rollout import RolloutOutput
from .streaming import Chunk, StreamSample, shift, streaming_rollout
from .train_config import PRECISIONS, TrainConfig


def rollout_loss(model: torch.nn.Module, batch: dict[str, torch.Tensor], cfg: TrainConfig,
                 info: DatasetInfo, device: torch.device, precision: str = "fp32") -> LossTerms:
    """Roll the model over a batch and score frames 2..T against the observed grids.
    ``model`` is an :class:`OGMNet` or its DDP wrapper (whose forward is the rollout). The
    rollout runs under ``precision``'s autocast; the loss is always float32 (MS-SSIM's constants
    C1 = 1e-4, C2 = 9e-4 are below bf16's resolution near 1)."""
    grids = batch["grids"].to(device)
    visible = batch["visible"].to(device)
    features = batch.get("features")
    dtype = PRECISIONS[precision]
    with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
        out = model(grids, cfg.model.tau_i, farneback=info.farneback,
                    detach_feedback=cfg.detach_feedback,
                    features=None if features is None else features.to(device))
    return segment_loss(out, grids, visible, cfg.loss, cfg.model.tau_i)


def segment_loss(out: RolloutOutput, grids: torch.Tensor, visible: torch.Tensor,
                 loss: LossConfig, tau_i: int) -> LossTerms:
    """:func:`ogm_loss` of a rollout over segments ``grids`` / ``visible`` ``(N, T, H, W)``,
    frames 2..T, in float32."""
    comp = None if out.compensation is None else out.compensation.float()
    reference = reference_visible = None
    if loss.dynamic_weight > 0:
        # Step j predicts frame j + 1 from the last observed grid, frame min(j, tau_i - 1).
        ref = torch.arange(grids.shape[1] - 1, device=grids.device).clamp(max=tau_i - 1)
        reference, reference_visible = grids[:, ref], visible[:, ref]
    return ogm_loss(out.logits.float(), grids[:, 1:], visible[:, 1:], inputs=out.inputs.float(),
                    compensation=comp, config=loss, input_visible=visible[:, :-1],
                    reference=reference, reference_visible=reference_visible,
                    prior=None if out.prior is None else out.prior.float())


@torch.no_grad()
def validate(model: OGMNet, loader: DataLoader, cfg: TrainConfig, info: DatasetInfo,
             dist_info: DistInfo) -> float:
    """Mean total loss per segment over the validation split (all ranks together; under DDP the
    sampler pads the split to a multiple of the world size, so a few segments count twice)."""
    model.eval()
    total = torch.zeros(2, dtype=torch.float64)
    for batch in loader:
        terms = rollout_loss(model, batch, cfg, info, dist_info.device)
        n = batch["grids"].shape[0]
        total += torch.tensor([float(terms.total) * n, n], dtype=torch.float64)
    model.train()
    if dist_info.world > 1:
        dist.all_reduce(total)
    return float(total[0] / total[1]) if total[1] > 0 else math.nan


@dataclass
class _ChunkTensors:
    """Every output of a chunk that has a target, each ``(1, S, H, W)`` float32: logits,
    targets, visibility, inputs, compensation (None for non-Diff models), the visibility of each
    step's input frame, and the last observed grid before each target with its visibility (the
    dynamic-cell term's reference; zero where that grid is not in the stream), and the
    compensation prior inside each compensation (zero where none)."""

    logits: Tensor
    target: Tensor
    visible: Tensor
    inputs: Tensor
    compensation: Tensor | None
    input_visible: Tensor
    reference: Tensor
    reference_visible: Tensor
    prior: Tensor


def _chunk_tensors(chunk: Chunk, samples: list[StreamSample]) -> _ChunkTensors | None:
    logits, targets, visible, inputs, comps, input_vis, refs, ref_vis = ([] for _ in range(8))
    priors: list[Tensor] = []

    def grid(b: int, r: int, source: tuple[int, tuple[int, int]] | None) -> tuple[Tensor, Tensor]:
        s = samples[b]
        if source is None:
            return torch.zeros_like(s.ogm[r]), torch.zeros_like(s.visible[r])
        return shift(s.ogm[source[0]], *source[1]), shift(s.visible[source[0]], *source[1])

    def add(b: int, logit: Tensor, x: Tensor, comp: Tensor | None, r: int, sh: tuple[int, int],
            source: tuple[int, tuple[int, int]] | None,
            reference: tuple[int, tuple[int, int]] | None, prior: Tensor | None):
        s = samples[b]
        logits.append(logit.float())
        priors.append(torch.zeros_like(logit, dtype=torch.float32) if prior is None else prior.float())
        targets.append(shift(s.ogm[r], *sh))
        visible.append(shift(s.visible[r], *sh))
        inputs.append(x.float())
        comps.append(None if comp is None else comp.float())
        seen = grid(b, r, source)
        input_vis.append(seen[1])
        # An observed step's reference is its own input: shift it once.
        ref, rv = seen if reference == source else grid(b, r, reference)
        refs.append(ref)
        ref_vis.append(rv)

    for o in chunk.steps:
        add(o.b, o.logit, o.inputs, o.compensation, o.target, o.shift, o.source, o.source, o.prior)
    for br in chunk.branches:
        # A branch's first step reads the last observed scan: every step's reference.
        last_observed = br.sources[0] if br.sources else None
        for k, tg in enumerate(br.targets):
            if tg is not None:
                add(br.b, br.logits[k], br.inputs[k],
                    None if br.compensation is None else br.compensation[k], *tg,
                    br.sources[k] if br.sources else None, last_observed,
                    None if br.prior is None else br.prior[k])
    if not logits:
        return None
    comp = None if comps[0] is None else torch.stack(comps)[None]
    return _ChunkTensors(*(torch.stack(t)[None] for t in (logits, targets, visible, inputs)),
                         comp, *(torch.stack(t)[None] for t in (input_vis, refs, ref_vis)),
                         torch.stack(priors)[None])


def stream_loss(model: OGMNet, samples: list[StreamSample], cfg: TrainConfig,
                info: StreamDatasetInfo, device: torch.device, backward: bool,
                precision: str = "fp32") -> LossTerms:
    """The paper's cost over a batch of streams (see the module docstring); with ``backward``
    each truncated chunk's share of the gradient is accumulated as the rollout goes. Returns
    the terms averaged over chunks (detached). As in :func:`rollout_loss`, the rollout runs
    under ``precision``'s autocast and each chunk's loss (and its backward) in float32."""
    samples = [StreamSample(s.plan, s.index, s.ogm.to(device), s.visible.to(device), s.drops)
               for s in samples]
    length = samples[0].length
    chunks = math.ceil(length / cfg.tbptt)
    sums: dict[str, float] = {}

    dtype = PRECISIONS[precision]

    def on_chunk(chunk: Chunk) -> None:
        with torch.autocast(device.type, enabled=False):   # the loss and backward in float32
            t = _chunk_tensors(chunk, samples)
            if t is None:
                return
            terms = ogm_loss(t.logits, t.target, t.visible,
                             inputs=t.inputs if t.compensation is not None else None,
                             compensation=t.compensation, config=cfg.loss,
                             input_visible=t.input_visible, reference=t.reference,
                             reference_visible=t.reference_visible,
                             prior=t.prior if cfg.model.compensation_prior != "none" else None)
            if backward:
                (terms.total / chunks).backward()
        for k, v in terms.as_floats().items():
            sums[k] = sums.get(k, 0.0) + v / chunks

    with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
        streaming_rollout(model, samples, info.formulation.rolling.stride_cells,
                          lambda j: j % cfg.branch_every == 0, info.farneback, cfg.tbptt, on_chunk)
    t = {k: torch.tensor(v) for k, v in sums.items()}
    return LossTerms(t.get("loss", torch.tensor(math.nan)), t.get("ce", torch.tensor(math.nan)),
                     t.get("l2"), t.get("msssim"), t.get("difference"), t.get("dynamic"))


@torch.no_grad()
def validate_streams(model: OGMNet, loader: DataLoader, cfg: TrainConfig,
                     info: StreamDatasetInfo, device: torch.device) -> float:
    model.eval()
    total, n = 0.0, 0
    for batch in loader:
        total += float(stream_loss(model, batch, cfg, info, device, False).total) * len(batch)
        n += len(batch)
    model.train()
    return total / n if n else math.nan
