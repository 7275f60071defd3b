"""Two exported forms of the skip learner's decoder that onnxruntime might run faster, each timed
against the form that ships, at the shipped models' shapes. Neither is used: this is the
measurement that says so (README, "Runtime performance").

    python scripts/bench_decoder_rewrites.py [--threads 1] [--rounds 20] [--backend onnxruntime]

* ``ConvTranspose2d(k=4, s=2, p=1)`` as a 3x3 convolution to 4x the channels and a
  ``PixelShuffle(2)`` (ONNX ``DepthToSpace``): the same math on ordinary convolution kernels, at
  2.25x the multiply-adds (each output phase uses 2x2 of the 3x3 taps).
* The refine block's first convolution, whose input (upsampled + skip channels: 11 at the
  realtime's size, 19 at the default's) is not a multiple of the 8-channel blocks of
  onnxruntime's NCHWc kernels, with the skip zero-padded (ONNX ``Pad``) to 16, 24 or 32.

Every form runs through the runtime's own backend (``ogm_infer.backends.make_backend``, fp32, the
session settings the runtime uses). Outputs are checked equal (to float rounding) before anything
is timed; the forms run in turns, round after round, and the medians are printed with their
ratio.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
import torch.nn.functional as F
from torch import nn

from ogm_infer.backends import Backend, SessionConfig, make_backend
from ogm_infer.cpu_features import CpuFeatures

# The forms are the same function; float32 reassociation alone moves outputs by ~1e-6.
EQUAL_ATOL = 1e-4


class SubPixelConvTranspose(nn.Module):
    """``ct`` (``ConvTranspose2d(k=4, s=2, p=1)``) as conv3x3 -> PixelShuffle(2).

    Output row ``2m + a`` reads input rows ``m + dy`` (dy in -1, 0, 1) through kernel row
    ``ky = a + 1 - 2 dy`` when that is in 0..3; the same for columns. Phase ``(a, b)`` of output
    channel ``o`` is conv channel ``4 o + 2 a + b``, PixelShuffle's order."""

    def __init__(self, ct: nn.ConvTranspose2d) -> None:
        super().__init__()
        w = ct.weight.detach()                                    # (in, out, 4, 4)
        cin, cout = w.shape[:2]
        wc = torch.zeros(cout, 2, 2, cin, 3, 3)
        for a in range(2):
            for b in range(2):
                for u in range(3):
                    for v in range(3):
                        ky, kx = a + 3 - 2 * u, b + 3 - 2 * v
                        if 0 <= ky < 4 and 0 <= kx < 4:
                            wc[:, a, b, :, u, v] = w[:, :, ky, kx].T
        self.conv = nn.Conv2d(cin, 4 * cout, 3, padding=1)
        with torch.no_grad():
            self.conv.weight.copy_(wc.reshape(4 * cout, cin, 3, 3))
            self.conv.bias.copy_(ct.bias.detach().repeat_interleave(4))
        self.shuffle = nn.PixelShuffle(2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.shuffle(self.conv(x))


class Refine(nn.Module):
    """The skip decoder's refine block; ``pad_to`` zero-pads the skip so the first conv reads
    that many channels (its extra weights are zero: the same function)."""

    def __init__(self, hidden: int, skip: int, pad_to: int | None = None) -> None:
        super().__init__()
        self.pad = 0 if pad_to is None else pad_to - hidden - skip
        self.c1 = nn.Conv2d(hidden + skip + self.pad, hidden, 3, padding=1)
        self.c2 = nn.Conv2d(hidden, 1, 3, padding=1)

    def padded_like(self, other: Refine) -> Refine:
        with torch.no_grad():
            self.c1.weight.zero_()
            self.c1.weight[:, :other.c1.in_channels] = other.c1.weight
            self.c1.bias.copy_(other.c1.bias)
            self.c2.load_state_dict(other.c2.state_dict())
        return self

    def forward(self, up: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        if self.pad:
            skip = F.pad(skip, (0, 0, 0, 0, 0, self.pad))
        return self.c2(torch.relu(self.c1(torch.cat([up, skip], 1))))


def exported(forms: dict[str, nn.Module], args: tuple[torch.Tensor, ...], backend: str,
             threads: int, where: Path) -> Backend:
    """``forms`` exported to ONNX (one graph each, named by its key, output ``y``) in ``where``,
    loaded into one backend."""
    names = [f"x{i}" for i in range(len(args))]
    for k, m in forms.items():
        torch.onnx.export(m.eval(), args, str(where / f"{k}.onnx"), opset_version=17,
                          dynamo=False, input_names=names, output_names=["y"])
    return make_backend(backend, where, list(forms),
                        SessionConfig(intra_op_threads=threads, precision="fp32", warmup=False))


def race(label: str, forms: dict[str, nn.Module], args: tuple[torch.Tensor, ...], backend: str,
         threads: int, rounds: int) -> None:
    feeds = {f"x{i}": a.numpy() for i, a in enumerate(args)}
    with tempfile.TemporaryDirectory() as tmp:
        be = exported(forms, args, backend, threads, Path(tmp))
        outs = {k: be.run(k, feeds)["y"] for k in forms}
        first = next(iter(outs.values()))
        err = max(float(np.abs(o - first).max()) for o in outs.values())
        if err > EQUAL_ATOL:
            raise SystemExit(f"{label}: the forms differ by {err:.1e} (> {EQUAL_ATOL:g}); "
                             "nothing timed")
        times: dict[str, list[float]] = {k: [] for k in forms}
        for _ in range(rounds):
            for k in forms:
                t0 = time.perf_counter()
                for _ in range(5):
                    be.run(k, feeds)
                times[k].append((time.perf_counter() - t0) / 5 * 1e3)
    base = float(np.median(times[next(iter(times))]))
    cells = "  ".join(f"{k} {np.median(t):.3f} ms ({np.median(t) / base:.2f}x)"
                      for k, t in times.items())
    print(f"{label:<44} {cells}   max |diff| {err:.1e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--backend", default="onnxruntime")
    args = ap.parse_args()
    torch.manual_seed(0)
    print(f"{CpuFeatures.detect().describe()}; {args.backend} (onnxruntime {ort.__version__}), "
          f"{args.threads} thread(s), median of "
          f"{args.rounds} rounds")
    # (in, out, input side) of each model's two upsamplings; realtime then default.
    for cin, cout, side in ((16, 8, 32), (8, 8, 64), (32, 16, 64), (16, 16, 128)):
        ct = nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1)
        race(f"ConvTranspose {cin}->{cout} at {side}x{side}",
             {"transposed": ct, "sub-pixel": SubPixelConvTranspose(ct)},
             (torch.randn(1, cin, side, side),), args.backend, args.threads, args.rounds)
    for hidden, side, pads in ((8, 128, (16,)), (16, 256, (24, 32))):
        plain = Refine(hidden, 3)
        forms: dict[str, nn.Module] = {"as shipped": plain}
        forms |= {f"padded to {p}": Refine(hidden, 3, p).padded_like(plain) for p in pads}
        race(f"refine {hidden}+3 -> {hidden} -> 1 at {side}x{side}", forms,
             (torch.randn(1, hidden, side, side), torch.randn(1, 3, side, side)),
             args.backend, args.threads, args.rounds)


if __name__ == "__main__":
    main()
