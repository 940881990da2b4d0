"""BlazePose's image geometry: the person detector's anchors and boxes, and rotated regions.

Numbers from MediaPipe's pose graphs (``pose_detection_cpu.pbtxt``, ``pose_landmark_by_roi``,
``pose_detection_to_roi``, ``pose_landmarks_to_roi``; Apache-2.0), re-implemented here with
numpy and OpenCV:
- the detector is an SSD on a 224 x 224 window with 2254 anchors (5 layers, strides 8, 16, 32,
  32, 32, two anchors per cell on a layer, fixed anchor size); each anchor regresses a face box
  (centre, size) and 4 keypoints (0: hip centre, 1: a point whose distance from the hip centre
  is the body's radius, in the direction of the head; 2, 3: the upper body's);
- a person's region of interest is a square centred on a keypoint, rotated so that a second
  keypoint lies straight above it, its side ``2 * 1.25 * |k1 - k0|``.
A region maps a (side x side) crop to the image as ``centre + R(angle) @ (u, v)``, with (u, v)
the crop position about its centre in image pixels and R the rotation in image axes (y down).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "DETECTOR_INPUT",
    "Region",
    "Window",
    "decode_detections",
    "detector_windows",
    "region_from_keypoints",
    "ssd_anchors",
    "weighted_nms",
]

DETECTOR_INPUT = 224
_STRIDES = (8, 16, 32, 32, 32)
_SCORE_CLIP = 100.0
REGION_SCALE = 1.25


@dataclass(frozen=True)
class Region:
    """A square, rotated crop of an image: ``centre`` (2,) pixels, ``side`` pixels, ``angle``
    radians (0: upright; positive turns the crop's up towards the image's +x)."""

    centre: np.ndarray
    side: float
    angle: float

    def crop_to_image(self, size: int) -> np.ndarray:
        """(2, 3) affine map from a (size x size) crop's pixels to the image's."""
        cos, sin = np.cos(self.angle), np.sin(self.angle)
        rotation = np.array([[cos, -sin], [sin, cos]]) * (self.side / size)
        offset = np.asarray(self.centre, float) - rotation @ np.full(2, size / 2.0)
        return np.hstack([rotation, offset[:, None]])

    def crop(self, image: np.ndarray, size: int) -> np.ndarray:
        """The (size, size, C) crop of ``image`` (zeros outside it)."""
        return cv2.warpAffine(
            image,
            self.crop_to_image(size),
            (size, size),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )

    def to_image(self, points: np.ndarray, size: int) -> np.ndarray:
        """(..., 2) crop pixels of a (size x size) crop -> image pixels."""
        affine = self.crop_to_image(size)
        return points @ affine[:, :2].T + affine[:, 2]

    def corners(self) -> np.ndarray:
        """(4, 2) image pixels of the crop's corners."""
        half = self.side / 2.0
        local = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
        cos, sin = np.cos(self.angle), np.sin(self.angle)
        return local @ np.array([[cos, -sin], [sin, cos]]).T + self.centre


def region_from_keypoints(
    centre: np.ndarray, towards_head: np.ndarray, scale: float = REGION_SCALE
) -> Region:
    """The region about ``centre`` (2,) turned so that ``towards_head`` (2,) lies above it,
    side ``2 * scale * |towards_head - centre|`` (MediaPipe's alignment, target angle 90 deg)."""
    step = np.asarray(towards_head, float) - np.asarray(centre, float)
    angle = np.pi / 2 - np.arctan2(-step[1], step[0])
    angle = (angle + np.pi) % (2 * np.pi) - np.pi
    return Region(np.asarray(centre, float), 2.0 * scale * float(np.hypot(*step)), float(angle))


@dataclass(frozen=True)
class Window:
    """A square window of the image the detector looks through: top-left ``origin`` (2,) and
    ``side`` in pixels; it may reach past the image, which is padded with zeros."""

    origin: np.ndarray
    side: float

    def crop(self, image: np.ndarray, size: int = DETECTOR_INPUT) -> np.ndarray:
        """The window's part of ``image`` scaled to (size, size), zeros past the image's edges."""
        scale = size / self.side
        shift = -np.asarray(self.origin, float) * scale
        affine = np.array([[scale, 0, shift[0]], [0, scale, shift[1]]])
        return cv2.warpAffine(image, affine, (size, size), flags=cv2.INTER_LINEAR)

    def to_image(self, normalized: np.ndarray) -> np.ndarray:
        """(..., 2) positions in [0, 1] of the window -> image pixels."""
        return self.origin + normalized * self.side


def detector_windows(width: int, height: int, tiles: int) -> list[Window]:
    """The whole (letterboxed) image, then ``tiles`` squares of the short side's size spread
    along the long side. A person far from a portrait camera is a few pixels tall in the
    letterboxed whole and whole again in a tile."""
    long_side, short_side = max(width, height), min(width, height)
    windows = [Window(np.array([(width - long_side) / 2, (height - long_side) / 2]), long_side)]
    if tiles < 1 or long_side == short_side:
        return windows
    for offset in np.linspace(0, long_side - short_side, tiles):
        origin = np.array([offset, 0.0]) if width > height else np.array([0.0, offset])
        windows.append(Window(origin, short_side))
    return windows


def ssd_anchors(input_size: int = DETECTOR_INPUT, strides=_STRIDES) -> np.ndarray:
    """(N, 2) anchor centres in [0, 1] of the window, in the detector's output order: layer by
    layer, row by row, cell by cell, then the anchors of a cell (2 per cell and layer; layers of
    one stride share their cells)."""
    anchors = []
    layer = 0
    while layer < len(strides):
        same = 1
        while layer + same < len(strides) and strides[layer + same] == strides[layer]:
            same += 1
        cells = int(np.ceil(input_size / strides[layer]))
        y, x = np.meshgrid((np.arange(cells) + 0.5) / cells, (np.arange(cells) + 0.5) / cells,
                           indexing="ij")  # fmt: skip
        centres = np.stack([x.ravel(), y.ravel()], axis=1)
        anchors.append(np.repeat(centres, 2 * same, axis=0))
        layer += same
    return np.concatenate(anchors)


def decode_detections(
    regressors: np.ndarray,
    logits: np.ndarray,
    anchors: np.ndarray,
    min_score: float = 0.5,
    input_size: int = DETECTOR_INPUT,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The detector's raw outputs -> the anchors that fire.

    Args:
        regressors: (N, 12) per anchor: face box centre x, y, width, height, then 4 keypoints
            (x, y), in input pixels relative to the anchor.
        logits: (N,) or (N, 1) scores before the sigmoid.
        anchors: (N, 2) from :func:`ssd_anchors`.
        min_score: the least score (after the sigmoid) of an anchor that fires.
        input_size: the detector's input side in pixels, the regressors' unit.

    Returns:
        boxes (M, 4) as x0, y0, x1, y1, keypoints (M, 4, 2), both in [0, 1] of the window, and
        scores (M,).
    """
    logits = np.clip(np.asarray(logits, float).reshape(-1), -_SCORE_CLIP, _SCORE_CLIP)
    if regressors.shape != (len(anchors), 12) or logits.shape != (len(anchors),):
        raise ValueError(
            f"{len(anchors)} anchors need regressors (N, 12) and scores (N,), got "
            f"{regressors.shape} and {logits.shape}"
        )
    scores = 1.0 / (1.0 + np.exp(-logits))
    fire = np.flatnonzero(scores >= min_score)
    raw = regressors[fire] / input_size
    centre = raw[:, :2] + anchors[fire]
    half = raw[:, 2:4] / 2
    boxes = np.hstack([centre - half, centre + half])
    keypoints = raw[:, 4:].reshape(-1, 4, 2) + anchors[fire][:, None]
    return boxes, keypoints, scores[fire]


def _iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    top_left = np.maximum(box[:2], boxes[:, :2])
    bottom_right = np.minimum(box[2:], boxes[:, 2:])
    overlap = np.prod(np.clip(bottom_right - top_left, 0, None), axis=1)
    area = np.prod(box[2:] - box[:2])
    areas = np.prod(boxes[:, 2:] - boxes[:, :2], axis=1)
    return overlap / np.maximum(area + areas - overlap, 1e-12)


def weighted_nms(
    boxes: np.ndarray, keypoints: np.ndarray, scores: np.ndarray, iou: float = 0.3
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MediaPipe's weighted non-maximum suppression: the best box and every box overlapping it
    by more than ``iou`` merge into their score-weighted mean, with the best one's score.

    Args:
        boxes: (M, 4) x0, y0, x1, y1 (any common unit).
        keypoints: (M, J, 2) in the boxes' unit.
        scores: (M,).
        iou: the overlap (intersection over union) above which a box merges into the best.

    Returns:
        The merged boxes (D, 4), keypoints (D, J, 2) and scores (D,), best first.
    """
    order = np.argsort(-scores, kind="stable")
    boxes, keypoints, scores = boxes[order], keypoints[order], scores[order]
    left = np.ones(len(scores), bool)
    merged_boxes, merged_keypoints, merged_scores = [], [], []
    for best in range(len(scores)):
        if not left[best]:
            continue
        cluster = np.flatnonzero(left)
        cluster = cluster[_iou(boxes[best], boxes[cluster]) > iou]
        cluster = np.union1d(cluster, [best])
        left[cluster] = False
        weights = scores[cluster] / scores[cluster].sum()
        merged_boxes.append(weights @ boxes[cluster])
        merged_keypoints.append(np.tensordot(weights, keypoints[cluster], axes=1))
        merged_scores.append(scores[best])
    if not merged_scores:
        return np.zeros((0, 4)), np.zeros((0, keypoints.shape[1], 2)), np.zeros(0)
    return np.array(merged_boxes), np.array(merged_keypoints), np.array(merged_scores)
