"""The Diff learner's compensation beside what actually changed, for one or more checkpoints.

For one segment and its last init-phase step (input: the last observed grid; target: the next
observed grid), the first panel shows the cells that change between them, both visible:
entered green, left red, unchanged occupied grey. Each checkpoint's panel shows its
compensation on the same cells (green positive, red negative, the paper's Figure 7 colours).
The bottom row zooms onto the window with the most changed object cells. This is the picture of
``ogm-eval``'s compensation measure: a field that carries motion is near zero on static
structure and a signed pair on each mover.

    python scripts/plot_compensation.py --data /work/ogm_data/test128 \
        --checkpoint A/best.pt B/best.pt --label "no skip" "skip" --out docs/img/compensation.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from ogm_datasets.images import compensation_image  # noqa: E402
from ogm_evaluation.metrics import compensation_counts, compensation_measures  # noqa: E402
from ogm_infer.features import FarnebackParams  # noqa: E402
from ogm_models.checkpoint import load_checkpoint  # noqa: E402
from ogm_models.dataset import open_dataset  # noqa: E402
from ogm_models.rollout import rollout  # noqa: E402


def change_image(before: np.ndarray, after: np.ndarray, visible: np.ndarray) -> np.ndarray:
    rgb = np.zeros((*before.shape, 3), dtype=np.uint8)
    rgb[(before > 0) & (after > 0)] = (110, 110, 110)
    rgb[visible & (after > before)] = (0, 230, 0)
    rgb[visible & (after < before)] = (230, 0, 0)
    return rgb


def busiest_window(changed: np.ndarray, size: int) -> tuple[int, int]:
    """Top-left corner of the ``size`` x ``size`` window holding the most changed cells."""
    c = np.pad(np.cumsum(np.cumsum(changed.astype(np.int64), 0), 1), ((1, 0), (1, 0)))
    sums = c[size:, size:] - c[:-size, size:] - c[size:, :-size] + c[:-size, :-size]
    r, col = np.unravel_index(int(np.argmax(sums)), sums.shape)
    return int(r), int(col)


def pick_segment(info, segments: list) -> Path:
    """The segment whose last init-phase step changes the most object cells."""
    best, best_count = None, -1
    for rec in segments:
        seg = np.load(info.root / rec.file)
        t0 = int(seg["t0_index"])
        ogm, vis, obj = seg["ogm"], seg["visible"], seg["objects"]
        changed = (ogm[t0] != ogm[t0 + 1]) & vis[t0] & vis[t0 + 1] & (obj[t0] | obj[t0 + 1])
        if int(changed.sum()) > best_count:
            best, best_count = info.root / rec.file, int(changed.sum())
    return best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, type=Path, help="segments dataset (ogm-prepare)")
    p.add_argument("--checkpoint", required=True, nargs="+")
    p.add_argument("--label", nargs="+", help="one per checkpoint (default: the file's folder)")
    p.add_argument("--segment", help="segment file name (default: most changed object cells)")
    p.add_argument("--zoom", type=int, default=32, help="side of the zoomed window, cells")
    p.add_argument("--out", required=True, type=Path)
    args = p.parse_args()
    labels = args.label or [Path(c).parent.name for c in args.checkpoint]
    if len(labels) != len(args.checkpoint):
        p.error("give one --label per --checkpoint")
    torch.set_num_threads(1)

    info = open_dataset(args.data)
    path = info.root / args.segment if args.segment else pick_segment(info, info.records)
    seg = np.load(path)
    t0 = int(seg["t0_index"])
    grids = seg["ogm"].astype(np.float32)
    before, after = grids[t0], grids[t0 + 1]
    visible = seg["visible"][t0] & seg["visible"][t0 + 1]
    changed = (before != after) & visible
    obj = seg["objects"][t0] | seg["objects"][t0 + 1]
    r0, c0 = busiest_window(changed & obj, args.zoom)

    panels = [("what changed (entered green, left red)", change_image(before, after, visible))]
    for ckpt, label in zip(args.checkpoint, labels):
        ck = load_checkpoint(ckpt)
        farneback = FarnebackParams.from_dict(ck.metadata.get("farneback", info.manifest["farneback"]))
        with torch.no_grad():
            out = rollout(ck.model.eval(), torch.from_numpy(grids[None]), tau_i=t0 + 1,
                          farneback=farneback)
        comp = out.compensation[0, t0].numpy()
        # ogm-eval's measure on this one step (1-based step t0 + 1: input frame t0, target t0 + 1).
        ratio, changed_mean, _ = compensation_measures(
            compensation_counts(comp[None], grids, seg["visible"], [t0 + 1]))[0]
        panels.append((f"{label}: |c| changed {changed_mean:.3f}, ratio {ratio:.1f}",
                       compensation_image(comp)))

    fig, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels), 8.4), squeeze=False)
    for k, (title, img) in enumerate(panels):
        axes[0, k].imshow(img, interpolation="nearest")
        axes[0, k].add_patch(plt.Rectangle((c0 - 0.5, r0 - 0.5), args.zoom, args.zoom,
                                           fill=False, edgecolor="yellow", linewidth=1))
        axes[0, k].set_title(title, fontsize=9)
        axes[1, k].imshow(img[r0:r0 + args.zoom, c0:c0 + args.zoom], interpolation="nearest")
        axes[1, k].set_title("zoom (yellow box)", fontsize=9)
        for ax in axes[:, k]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"{path.stem}: step {t0 + 1} (input frame {t0 + 1}, target frame {t0 + 2})",
                 fontsize=10)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out} ({path.name})")


if __name__ == "__main__":
    main()
