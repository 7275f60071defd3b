"""The training loop: optimizer steps from where a run starts to ``cfg.steps``, validation and
checkpoints every ``val_every`` steps and at the end, a log row every ``log_every``.

``<out>/latest.pt`` is written at every validation, ``<out>/best.pt`` whenever the validation
loss improves; only the main process writes. ``latest.pt`` holds the loop's position and
generators (:mod:`ogm_models.train_state`), so a resumed run trains on what the run would have
trained on had it not stopped. With ``max_minutes`` the loop stops at the first step after that
much wall time and writes ``latest.pt`` there, without a validation (which would add a
candidate for ``best.pt`` that the run made in one go does not have). With ``patience`` it
ends at the validation that makes ``patience`` in a row without a lower loss than the best's
(counted in steps from the best's, so a resumed run counts on). Throughput counts training only.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from tqdm import tqdm

from .batch_loss import rollout_loss, stream_loss, validate, validate_streams
from .checkpoint import save_checkpoint
from .distributed import DistInfo
from .train_data import TrainData
from .train_log import LogWriter
from .train_restore import Start
from .train_state import capture


def _position(data: TrainData, start: Start) -> tuple[int, int]:
    """The epoch and batch the loop begins at: the resumed checkpoint's position (refused under
    another data order), or for a checkpoint without one the start of its step's epoch."""
    if start.state is None:
        return start.step // data.train_order.batches, 0
    start.state.check(data.order, start.resumed_from or "the checkpoint")
    return start.state.epoch, start.state.batch


def _past(deadline: float | None, dist_info: DistInfo) -> bool:
    """Whether the wall-time limit has passed, on any process (so that all stop together)."""
    if deadline is None:
        return False
    late = time.perf_counter() >= deadline
    if dist_info.world > 1:
        flag = torch.tensor([int(late)], device=dist_info.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        late = bool(flag.item())
    return late


def run_loop(data: TrainData, start: Start, model: torch.nn.Module, metadata: dict[str, Any],
             dist_info: DistInfo = DistInfo(), resume: bool = False,
             progress: bool = False) -> dict[str, Any]:
    """Train ``start.net`` (``model`` is it, or its DDP wrapper) on ``data`` under ``data.cfg``;
    every checkpoint records ``metadata`` with the best and the latest validation loss.
    Returns the summary: steps, best validation loss, training samples per second, the run
    folder, ``stopped``: whether ``max_minutes`` stopped the run before ``cfg.steps``, and
    ``patience_stop``: whether ``patience`` validations without a new best ended it there."""
    cfg, net, optimizer = data.cfg, start.net, start.optimizer
    out = Path(cfg.out)
    step, best, best_step = start.step, start.best, start.best_step
    epoch, batch_no = _position(data, start)
    if start.state is not None:
        start.state.restore_rng(dist_info)
    resume = resume or start.resumed_from is not None
    log = LogWriter(out / "train_log.csv", append=resume) if dist_info.is_main else None

    def checkpoint(val_loss: float) -> None:
        nonlocal best, best_step
        state = capture(epoch, batch_no, data.order, dist_info)
        # Every process keeps the best (the validation loss is the same on all), so that all
        # take the same patience decision.
        improved = val_loss < best
        if improved:
            best, best_step = val_loss, step
        if not dist_info.is_main:
            return
        meta = dict(metadata, best_val_loss=None if math.isinf(best) else best,
                    best_step=best_step, val_loss=None if math.isnan(val_loss) else val_loss)
        save_checkpoint(out / "latest.pt", net, optimizer, step, meta, state.to_payload())
        if improved:
            save_checkpoint(out / "best.pt", net, None, step, meta)

    def out_of_patience() -> bool:
        """``patience`` validations in a row since the best one lowered nothing."""
        return (cfg.patience is not None and best_step is not None
                and step - best_step >= cfg.patience * cfg.val_every)

    def validation_loss() -> float:
        if not data.val_count:
            return math.nan
        if data.streams:
            return validate_streams(net, data.val_loader, cfg, data.info, dist_info.device)
        return validate(net, data.val_loader, cfg, data.info, dist_info)

    bar = tqdm(total=cfg.steps, initial=step, disable=not (progress and dist_info.is_main),
               desc=cfg.model.name, unit="step", dynamic_ncols=True)
    begin = time.perf_counter()
    deadline = None if cfg.max_minutes is None else begin + 60.0 * cfg.max_minutes
    window_t, window_n = time.perf_counter(), 0
    total_samples, val_time = 0, 0.0
    stopped = False
    patience_stop = out_of_patience()   # a resumed run that had already stopped on it
    model.train()
    try:
        while step < cfg.steps and not stopped and not patience_stop:
            data.train_order.set_position(epoch, batch_no)
            for batch in data.train_loader:
                batch_epoch = epoch
                lr = cfg.learning_rate(step)
                for group in optimizer.param_groups:
                    group["lr"] = lr
                optimizer.zero_grad(set_to_none=True)
                if data.streams:   # the rollout accumulates each truncated chunk's gradient
                    terms = stream_loss(net, batch, cfg, data.info, dist_info.device, True,
                                        cfg.precision)
                    n = len(batch)
                else:
                    terms = rollout_loss(model, batch, cfg, data.info, dist_info.device,
                                         cfg.precision)
                    terms.total.backward()
                    n = batch["grids"].shape[0]
                if cfg.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
                optimizer.step()
                step += 1
                batch_no += 1
                if batch_no == data.train_order.batches:
                    epoch, batch_no = epoch + 1, 0
                window_n += n * dist_info.world
                total_samples += n * dist_info.world
                val_loss = math.nan
                done = step >= cfg.steps
                stopped = not done and _past(deadline, dist_info)
                if step % cfg.val_every == 0 or done:
                    val_start = time.perf_counter()
                    val_loss = validation_loss()
                    checkpoint(val_loss)
                    if not done and out_of_patience():
                        done = patience_stop = True
                        stopped = False
                    window_t += time.perf_counter() - val_start
                    val_time += time.perf_counter() - val_start
                elif stopped:
                    checkpoint(math.nan)
                if step % cfg.log_every == 0 or done or stopped or not math.isnan(val_loss):
                    now = time.perf_counter()
                    samples_per_s = window_n / max(now - window_t, 1e-9)
                    window_t, window_n = now, 0
                    row = {"step": step, "epoch": batch_epoch, "lr": lr,
                           "samples_per_s": round(samples_per_s, 3),
                           "val_loss": "" if math.isnan(val_loss) else val_loss,
                           "elapsed_s": round(now - begin, 2), **terms.as_floats()}
                    if log is not None:
                        log.write(row)
                    bar.set_postfix(loss=f"{row['loss']:.4f}", sps=f"{samples_per_s:.2f}")
                bar.update(1)
                if done or stopped:
                    break
    finally:
        bar.close()
        if log is not None:
            log.close()
    train_time = time.perf_counter() - begin - val_time
    return {"steps": step, "best_val_loss": None if math.isinf(best) else best,
            "samples_per_s": total_samples / max(train_time, 1e-9), "out": str(out),
            "stopped": stopped, "patience_stop": patience_stop}
