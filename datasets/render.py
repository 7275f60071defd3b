"""``ogm-render``: look at a grid sequence (a segment file) as PNG frames and an animated GIF.

    ogm-render SEGMENT.npz --out DIR [--gif] [--scale 2] [--montage N] [--key ogm]

Occupied cells are white, free cells black, unknown (not visible) cells grey; probability grids
(a float array such as a forecast's ``probs``) are grey-scale with unknown cells tinted blue.
Labelled objects are outlined in green, the car's own position at each frame is a red dot (the
grids are in the frame of ``t0``, so the car moves through them) and every image carries its
frame number. The GIF needs Pillow (the ``[train]`` extra); without it only PNGs are written.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ogm_infer.errors import InputError, OGMError
from ogm_infer.geometry import GridSpec, Pose2D, relative_transform
from .images import label

UNKNOWN_GREY = (128, 128, 128)
UNKNOWN_TINT = (40, 40, 110)
OBJECT_GREEN = (0, 200, 0)
EGO_RED = (230, 30, 30)


class RenderError(InputError):
    """The file holds no renderable ``(T, H, W)`` grid sequence."""


def colour_frame(grid: np.ndarray, visible: np.ndarray | None, binary: bool) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of one grid: probabilities as grey levels, unknown cells marked."""
    level = np.rint(np.clip(grid.astype(np.float32), 0.0, 1.0) * 255.0).astype(np.uint8)
    rgb = np.repeat(level[..., None], 3, axis=2)
    if visible is not None:
        rgb[~visible] = UNKNOWN_GREY if binary else UNKNOWN_TINT
    return rgb




def ego_pixels(poses: np.ndarray, t0: int, spec: GridSpec) -> np.ndarray:
    """``(T, 2)`` pixel (u, v) of the sensor at each frame in the grid of frame ``t0``."""
    t0_pose = Pose2D.from_array(poses[t0])
    M = spec.pixel_from_metric()
    return np.stack([(M @ relative_transform(t0_pose, Pose2D.from_array(p)))[:2, 2] for p in poses])


def render_sequence(data: dict[str, np.ndarray], key: str = "ogm", scale: int = 2,
                    spec: GridSpec | None = None) -> list[np.ndarray]:
    """RGB images, one per frame, of the ``(T, H, W)`` array ``data[key]`` with the overlays the
    segment provides (``visible``, ``objects``, ``frames``, ``t0_index``; the car's position from
    ``poses`` when the grid's ``spec`` is known)."""
    if key not in data:
        raise RenderError(f"no array {key!r}; the file holds {sorted(data)}")
    grids = data[key]
    if grids.ndim != 3:
        raise RenderError(f"{key!r} must be a (T, H, W) sequence, got shape {grids.shape}")
    if scale < 1:
        raise RenderError(f"scale must be at least 1, got {scale}")
    T, H, W = grids.shape
    if spec is not None and spec.shape != (H, W):
        raise RenderError(f"grid spec {spec.shape} does not match the grids' {(H, W)}")
    binary = grids.dtype in (np.uint8, bool) and int(grids.max(initial=0)) <= 1
    visible = data.get("visible")
    objects = data.get("objects")
    frames = data.get("frames", np.arange(T))
    t0 = int(data["t0_index"]) if "t0_index" in data else None
    ego = ego_pixels(data["poses"], t0, spec) if spec is not None and t0 is not None and "poses" in data else None
    images = []
    for t in range(T):
        rgb = colour_frame(grids[t], None if visible is None else visible[t].astype(bool), binary)
        rgb = cv2.resize(rgb, (W * scale, H * scale), interpolation=cv2.INTER_NEAREST)
        if objects is not None and objects[t].any():
            mask = cv2.resize(objects[t].astype(np.uint8), (W * scale, H * scale),
                              interpolation=cv2.INTER_NEAREST)
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(rgb, contours, -1, OBJECT_GREEN, max(1, scale // 2))
        if ego is not None:
            u, v = (ego[t] + 0.5) * scale
            cv2.circle(rgb, (int(round(u)), int(round(v))), max(2, 2 * scale), EGO_RED, -1, cv2.LINE_AA)
        text = f"k={t + 1}" + (" t0" if t == t0 else "") + f"  frame {int(frames[t])}"
        label(rgb, text)
        images.append(rgb)
    return images


def montage(images: list[np.ndarray], count: int, gap: int = 4) -> np.ndarray:
    """``count`` evenly spaced images side by side on a white background."""
    if not 1 <= count <= len(images):
        raise RenderError(f"montage needs 1..{len(images)} frames, got {count}")
    picks = np.unique(np.rint(np.linspace(0, len(images) - 1, count)).astype(int))
    h, w = images[0].shape[:2]
    out = np.full((h, len(picks) * (w + gap) - gap, 3), 255, dtype=np.uint8)
    for i, k in enumerate(picks):
        out[:, i * (w + gap):i * (w + gap) + w] = images[k]
    return out


def _spec_next_to(segment: Path) -> GridSpec | None:
    """The grid spec from the dataset manifest beside a segment file, if there is one."""
    manifest = segment.parent / "manifest.json"
    if not manifest.is_file():
        return None
    try:
        return GridSpec.from_dict(json.loads(manifest.read_text())["grid_spec"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise RenderError(f"{manifest}: no readable grid_spec ({e})") from None


def _write_png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise RenderError(f"{path}: could not write the image")


def render_file(segment: Path, out_dir: Path, gif: bool = False, key: str = "ogm", scale: int = 2,
                montage_frames: int = 0, fps: float = 5.0) -> list[Path]:
    """Render one sequence file into ``out_dir``; returns the files written."""
    try:
        with np.load(segment, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise RenderError(f"{segment}: file missing") from None
    except (OSError, ValueError) as e:
        raise RenderError(f"{segment}: not a readable .npz file ({e})") from None
    images = render_sequence(data, key, scale, _spec_next_to(segment))
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for t, rgb in enumerate(images):
        path = out_dir / f"{segment.stem}_{t + 1:02d}.png"
        _write_png(path, rgb)
        written.append(path)
    if montage_frames:
        path = out_dir / f"{segment.stem}_montage.png"
        _write_png(path, montage(images, montage_frames))
        written.append(path)
    if gif:
        try:
            from PIL import Image
        except ImportError:
            print("ogm-render: Pillow is not installed (pip install 'ogm-infer[train]'), "
                  "so no GIF; the PNG frames are written", file=sys.stderr)
        else:
            path = out_dir / f"{segment.stem}.gif"
            frames = [Image.fromarray(im) for im in images]
            frames[0].save(path, save_all=True, append_images=frames[1:],
                           duration=int(1000 / fps), loop=0)
            written.append(path)
    return written


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ogm-render", description=__doc__.split("\n\n")[0])
    p.add_argument("segment", type=Path, metavar="SEGMENT.npz")
    p.add_argument("--out", type=Path, required=True, help="folder for the images")
    p.add_argument("--gif", action="store_true", help="also an animated GIF (needs Pillow)")
    p.add_argument("--key", default="ogm", help="array to draw (default %(default)s)")
    p.add_argument("--scale", type=int, default=2, help="pixels per cell (default %(default)s)")
    p.add_argument("--montage", type=int, default=0, metavar="N",
                   help="also one image of N evenly spaced frames side by side")
    p.add_argument("--fps", type=float, default=5.0, help="GIF frame rate (default %(default)s)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        written = render_file(args.segment, args.out, args.gif, args.key, args.scale,
                              args.montage, args.fps)
    except OGMError as e:   # ours to report in one line; anything else is a bug: its traceback
        print(f"ogm-render: error: {e}", file=sys.stderr)
        return 2
    print(f"{len(written)} file(s) in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
