"""Grid pictures, one set for every tool that draws grids (``ogm-render``, ``ogm-predict``'s
forecast images, ``ogm-eval``'s figures): cell colours, the outcome and compensation colourings,
labels and scaling. numpy + OpenCV; ``(H, W, 3)`` uint8 RGB throughout.
"""

from __future__ import annotations

import cv2
import numpy as np

TP_GREEN = (0, 200, 0)
FP_BLUE = (40, 90, 255)
FN_RED = (230, 30, 30)
TN_BLACK = (0, 0, 0)
UNSEEN_GREY = (90, 90, 90)
UNSEEN_PREDICTED = (170, 170, 170)
NO_EVIDENCE_TINT = np.array((40, 40, 140), dtype=np.float32)
LABEL_YELLOW = (255, 220, 0)


def probability_image(prob: np.ndarray, unknown: np.ndarray | None = None) -> np.ndarray:
    """Grey levels ``255 p``, blue-tinted where ``unknown`` (no evidence) is set."""
    level = np.clip(prob.astype(np.float32), 0.0, 1.0) * 255.0
    rgb = np.repeat(level[..., None], 3, axis=2)
    if unknown is not None:
        rgb[unknown] = 0.5 * rgb[unknown] + 0.5 * NO_EVIDENCE_TINT
    return np.rint(rgb).astype(np.uint8)


def observed_image(occupied: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """An observed grid: occupied white, free black, unseen grey."""
    img = np.zeros((*occupied.shape, 3), np.uint8)
    img[occupied.astype(bool) & visible] = 255
    img[~visible] = UNSEEN_GREY
    return img


def outcome_image(prob: np.ndarray, occupied: np.ndarray, visible: np.ndarray,
                  threshold: float = 0.5) -> np.ndarray:
    """The decision ``prob >= threshold`` against what was seen: TP green, FP blue, FN red, TN
    black over visible cells; unseen cells grey (lighter where occupancy is predicted)."""
    pred = prob >= threshold
    truth = occupied.astype(bool) & visible
    rgb = np.zeros((*prob.shape, 3), dtype=np.uint8)
    rgb[~visible] = UNSEEN_GREY
    rgb[~visible & pred] = UNSEEN_PREDICTED
    rgb[visible & pred & truth] = TP_GREEN
    rgb[visible & pred & ~truth] = FP_BLUE
    rgb[visible & ~pred & truth] = FN_RED
    return rgb


def compensation_image(comp: np.ndarray) -> np.ndarray:
    """The Diff learner's compensation: positive values green, negative red, magnitude as
    brightness (the paper's Figure 7)."""
    c = np.clip(comp.astype(np.float32), -1.0, 1.0)
    rgb = np.zeros((*c.shape, 3), dtype=np.float32)
    rgb[..., 1] = np.maximum(c, 0.0) * 255.0
    rgb[..., 0] = np.maximum(-c, 0.0) * 255.0
    return np.rint(rgb).astype(np.uint8)


def label(img: np.ndarray, text: str) -> None:
    """Text on a dark box in the top-left corner, readable over any cell colour (in place)."""
    scale = max(0.3, img.shape[1] / 600.0)
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(img, (0, 0), (w + 6, h + base + 4), (0, 0, 0), -1)
    cv2.putText(img, text, (3, h + 2), cv2.FONT_HERSHEY_SIMPLEX, scale, LABEL_YELLOW, 1, cv2.LINE_AA)


def scaled(rgb: np.ndarray, scale: int) -> np.ndarray:
    """Each cell as a ``scale x scale`` block of pixels."""
    h, w = rgb.shape[:2]
    return cv2.resize(rgb, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
