"""Pictures of one forecast, as in the paper's Figure 6 (numpy and OpenCV; Pillow only for GIFs).

One column per predicted step ``t0 + 1 .. t0 + tau_P``, and a first column with the last observed
grid (the model's input at ``t0``). Rows, top to bottom:

* **probability**: the predicted occupancy as grey levels; cells without evidence (never visible
  in the observed grids, so the prediction there is the model's prior) are tinted blue;
* **errors** (where the future grid was observed): over the target's visible cells, true
  positives green, false positives blue, false negatives red, true negatives black (threshold
  0.5); cells not visible in the target are grey, lighter where the model predicts them occupied,
  so what the model claims behind occlusions stays in view;
* **persistence errors**, coloured the same way, for the baseline the model must beat;
* **compensation** (Diff models): green for values in ``(0, 1]``, red for ``[-1, 0)``, black 0,
  the brightness the magnitude.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ogm_infer.errors import InputError
from ogm_datasets.images import compensation_image, label, outcome_image, probability_image, scaled

GAP = 4


class ForecastImageError(InputError):
    """Arrays that do not describe one forecast (shapes, ranges), or an image that cannot be written."""


@dataclass(frozen=True)
class ForecastPicture:
    """What one forecast picture shows. Shapes: ``P`` predicted steps of ``(H, W)`` grids."""

    probs: np.ndarray                      # (P, H, W) predicted occupancy probabilities
    no_evidence: np.ndarray                # (H, W) bool
    observed: np.ndarray                   # (H, W) the last observed input (occupied & visible)
    target_occupied: np.ndarray | None = None   # (P, H, W) bool, observed later, in t0's frame
    target_visible: np.ndarray | None = None    # (P, H, W) bool
    baseline: np.ndarray | None = None     # (P, H, W) persistence probabilities
    compensation: np.ndarray | None = None  # (P, H, W) in [-1, 1]
    title: str = ""
    threshold: float = 0.5

    def __post_init__(self) -> None:
        if self.probs.ndim != 3:
            raise ForecastImageError(f"probs must be (P, H, W), got {self.probs.shape}")
        grid = self.probs.shape[1:]
        if self.no_evidence.shape != grid or self.observed.shape != grid:
            raise ForecastImageError(f"no_evidence {self.no_evidence.shape} and observed "
                                     f"{self.observed.shape} must be the grid shape {grid}")
        if (self.target_occupied is None) != (self.target_visible is None):
            raise ForecastImageError("target_occupied and target_visible come together")
        for name in ("target_occupied", "target_visible", "baseline", "compensation"):
            a = getattr(self, name)
            if a is not None and a.shape != self.probs.shape:
                raise ForecastImageError(f"{name} {a.shape} must match probs {self.probs.shape}")
        if not np.all(np.isfinite(self.probs)) or self.probs.min() < 0 or self.probs.max() > 1:
            raise ForecastImageError("probs must be finite probabilities in [0, 1]")












def auto_scale(shape: tuple[int, int], target: int = 192) -> int:
    """Pixels per cell so that a panel is about ``target`` pixels wide (at least 1)."""
    return max(1, int(round(target / max(shape))))


def picture_panels(pic: ForecastPicture, scale: int | None = None) -> list[list[np.ndarray]]:
    """Rows of labelled RGB panels (see the module docstring); every row has ``P + 1`` panels,
    the first column holding the observed input (and blanks in rows that have no t0 panel)."""
    scale = scale or auto_scale(pic.probs.shape[1:])
    P, H, W = pic.probs.shape
    blank = np.full((H * scale, W * scale, 3), 255, dtype=np.uint8)

    def panel(rgb: np.ndarray, text: str) -> np.ndarray:
        img = scaled(rgb, scale)
        label(img, text)
        return img

    observed = panel(probability_image(pic.observed, pic.no_evidence), "t0 input")
    rows = [[observed] + [panel(probability_image(pic.probs[k], pic.no_evidence), f"+{k + 1} p")
                          for k in range(P)]]
    if pic.target_occupied is not None:
        rows.append([blank] + [panel(outcome_image(pic.probs[k], pic.target_occupied[k],
                                                 pic.target_visible[k], pic.threshold),
                                     f"+{k + 1} model") for k in range(P)])
        if pic.baseline is not None:
            rows.append([blank] + [panel(outcome_image(pic.baseline[k], pic.target_occupied[k],
                                                     pic.target_visible[k], pic.threshold),
                                         f"+{k + 1} persist.") for k in range(P)])
    if pic.compensation is not None:
        rows.append([blank] + [panel(compensation_image(pic.compensation[k]), f"+{k + 1} comp.")
                               for k in range(P)])
    return rows


def montage_image(pic: ForecastPicture, scale: int | None = None) -> np.ndarray:
    """Every panel on one white sheet, with the title above."""
    rows = picture_panels(pic, scale)
    ph, pw = rows[0][0].shape[:2]
    ncol = len(rows[0])
    title_h = 24 if pic.title else 0
    sheet = np.full((title_h + len(rows) * (ph + GAP), ncol * (pw + GAP) - GAP, 3), 255, np.uint8)
    if pic.title:
        cv2.putText(sheet, pic.title, (4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for r, row in enumerate(rows):
        y = title_h + r * (ph + GAP)
        for c, img in enumerate(row):
            sheet[y:y + ph, c * (pw + GAP):c * (pw + GAP) + pw] = img
    return sheet


def animation_frames(pic: ForecastPicture, scale: int | None = None) -> list[np.ndarray]:
    """One image per predicted step: that step's panels stacked top to bottom."""
    rows = picture_panels(pic, scale)
    frames = []
    for k in range(1, len(rows[0])):
        column = [row[k] for row in rows]
        ph, pw = column[0].shape[:2]
        img = np.full((len(column) * (ph + GAP) - GAP, pw, 3), 255, np.uint8)
        for r, panel in enumerate(column):
            img[r * (ph + GAP):r * (ph + GAP) + ph] = panel
        frames.append(img)
    return frames


def write_png(path: Path, rgb: np.ndarray) -> Path:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise ForecastImageError(f"{path}: could not write the image")
    return path


def write_forecast_images(pic: ForecastPicture, out_dir: Path, stem: str, gif: bool = False,
                          scale: int | None = None, fps: float = 4.0) -> list[Path]:
    """``<stem>.png`` (the montage) and, when ``gif`` and Pillow is importable, ``<stem>.gif``.
    Returns the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [write_png(out_dir / f"{stem}.png", montage_image(pic, scale))]
    if gif:
        try:
            from PIL import Image
        except ImportError:  # Pillow is in the [train] extra only; the PNG is the main output
            return written
        frames = [Image.fromarray(f) for f in animation_frames(pic, scale)]
        path = out_dir / f"{stem}.gif"
        frames[0].save(path, save_all=True, append_images=frames[1:],
                       duration=int(1000 / fps), loop=0)
        written.append(path)
    return written
