"""The pinhole canvas a view is drawn on, its one warp through the lens distortion, and the
room's planes drawn onto it (each clipped to the part in front of the camera, then one
``cv2.warpPerspective``). A camera's background is cached: it does not move."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..cameras.camera import Camera
from .room import Plane, Room

__all__ = [
    "Canvas",
    "NEAR",
    "background_for",
    "canvas_for",
    "to_image",
    "validate_camera",
    "warp_rectangle",
]

NEAR = 0.05  # metres: geometry closer to the camera than this is not drawn


def validate_camera(camera: Camera) -> None:
    """TypeError unless ``camera`` is a :class:`Camera`, ValueError unless it has an image size."""
    if not isinstance(camera, Camera):
        raise TypeError(
            f"camera must be an epipose_core.cameras.camera.Camera, got {type(camera)}"
        )
    if camera.width <= 0 or camera.height <= 0:
        raise ValueError(
            f"camera {camera.name!r} has no image size ({camera.width}x{camera.height}); "
            "the renderer needs width and height"
        )


@dataclass(frozen=True)
class Canvas:
    """The undistorted pinhole image everything is drawn on, and how it maps to the image."""

    K: np.ndarray  # (3, 3) intrinsics of the canvas (the camera's, shifted by the margin)
    width: int
    height: int
    map1: np.ndarray | None  # cv2.remap maps from image pixels to canvas pixels; None: identity
    map2: np.ndarray | None


def _lru_get(cache: OrderedDict, key, make, max_size: int):
    if key in cache:
        cache.move_to_end(key)
        return cache[key]
    value = make()
    cache[key] = value
    if len(cache) > max_size:
        cache.popitem(last=False)
    return value


_CANVAS_CACHE: OrderedDict = OrderedDict()
_BACKGROUND_CACHE: OrderedDict = OrderedDict()


def _make_canvas(camera: Camera) -> Canvas:
    width, height = camera.width, camera.height
    if camera.dist.size == 0 or not np.any(camera.dist):
        return Canvas(camera.K, width, height, None, None)
    # Each image pixel shows the canvas at its undistorted position; the canvas is grown to
    # hold all of them (barrel distortion pulls a wider field of view into the image).
    columns, rows = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    normalized = camera.undistort(np.stack([columns, rows], axis=-1))
    undistorted = camera.normalized_to_pixels(normalized)
    finite = np.isfinite(undistorted).all(axis=-1)
    if not finite.any():
        raise ValueError(f"camera {camera.name!r}: its distortion cannot be inverted anywhere")
    low = np.floor(undistorted[finite].min(axis=0)) - 2
    high = np.ceil(undistorted[finite].max(axis=0)) + 3
    # Strong distortion can fold far outwards: the canvas stays within one image size around.
    low = np.maximum(low, [-width, -height]).astype(int)
    high = np.minimum(high, [2 * width, 2 * height]).astype(int)
    K = camera.K.copy()
    K[:2, 2] -= low
    shifted = np.where(finite[..., None], undistorted - low, -10.0).astype(np.float32)
    map1, map2 = cv2.convertMaps(shifted[..., 0], shifted[..., 1], cv2.CV_16SC2)
    return Canvas(K, int(high[0] - low[0]), int(high[1] - low[1]), map1, map2)


def canvas_for(camera: Camera) -> Canvas:
    """The camera's :class:`Canvas` (cached by intrinsics, distortion and image size)."""
    key = (camera.K.tobytes(), camera.dist.tobytes(), camera.width, camera.height)
    return _lru_get(_CANVAS_CACHE, key, lambda: _make_canvas(camera), 32)


def to_image(canvas: np.ndarray, setup: Canvas) -> np.ndarray:
    """A drawn canvas as the camera's (H, W, 3) image, through the lens distortion (the canvas
    itself for a camera without distortion)."""
    if setup.map1 is None:
        return canvas
    return cv2.remap(
        canvas, setup.map1, setup.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )


# --- drawing planes ------------------------------------------------------------------------


def _clip_planes(setup: Canvas) -> list[tuple[np.ndarray, float]]:
    """Half-spaces (normal, offset), n . p + offset >= 0 in the camera frame, of the canvas's
    view frustum (one pixel of margin) and of the near plane."""
    K, e_z = setup.K, np.array([0.0, 0.0, 1.0])
    return [
        (e_z, -NEAR),
        (K[0] + 1.0 * e_z, 0.0),
        (setup.width * e_z - K[0], 0.0),
        (K[1] + 1.0 * e_z, 0.0),
        (setup.height * e_z - K[1], 0.0),
    ]


def _clip_polygon(points: list[np.ndarray], normal: np.ndarray, offset: float) -> list:
    """Sutherland-Hodgman: the part of a convex polygon (camera frame) in a half-space."""
    result = []
    for index, start in enumerate(points):
        end = points[(index + 1) % len(points)]
        start_side, end_side = start @ normal + offset, end @ normal + offset
        if start_side >= 0:
            result.append(start)
        if (start_side >= 0) != (end_side >= 0):
            result.append(start + start_side / (start_side - end_side) * (end - start))
    return result


def warp_rectangle(
    origin: np.ndarray,
    axis_u: np.ndarray,
    axis_v: np.ndarray,
    size: tuple[float, float],
    levels: Sequence[np.ndarray],
    R: np.ndarray,
    t: np.ndarray,
    setup: Canvas,
    interpolation: int = cv2.INTER_LINEAR,
):
    """Warp a textured 3D rectangle onto the canvas.

    Returns:
        None when no part of it is in view, else (x0, y0, patch (h, w, ...), mask (h, w) bool):
        the warped texture over the canvas region [y0:y0+h, x0:x0+w] and where it covers it.
    """
    size_u, size_v = size
    corners = [origin, origin + size_u * axis_u, origin + size_u * axis_u + size_v * axis_v]
    corners.append(origin + size_v * axis_v)
    polygon = [R @ corner + t for corner in corners]
    for normal, offset in _clip_planes(setup):
        polygon = _clip_polygon(polygon, normal, offset)
        if len(polygon) < 3:
            return None
    projected = np.array(polygon) @ setup.K.T
    projected = projected[:, :2] / projected[:, 2:]
    x0, y0 = np.maximum(np.floor(projected.min(axis=0)).astype(int), 0)
    x1 = min(int(np.ceil(projected[:, 0].max())) + 1, setup.width)
    y1 = min(int(np.ceil(projected[:, 1].max())) + 1, setup.height)
    if x1 <= x0 or y1 <= y0:
        return None
    # Plane (u, v, 1) -> canvas pixel, shifted to the region.
    plane_to_canvas = setup.K @ np.column_stack([R @ axis_u, R @ axis_v, R @ origin + t])
    plane_to_canvas = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]]) @ plane_to_canvas
    # Mip level: texture pixels per canvas pixel at the middle of the visible region.
    base = levels[0]
    texture_to_plane = np.diag([size_u / base.shape[1], size_v / base.shape[0], 1.0])
    texture_to_plane[:2, 2] = 0.5 * texture_to_plane[0, 0], 0.5 * texture_to_plane[1, 1]
    canvas_to_texture = np.linalg.inv(plane_to_canvas @ texture_to_plane)
    middle = np.append(projected.mean(axis=0) - [x0, y0], 1.0)
    mapped = canvas_to_texture @ middle
    projective = np.outer(mapped[:2] / mapped[2], canvas_to_texture[2, :2])
    jacobian = (canvas_to_texture[:2, :2] - projective) / mapped[2]
    scale = np.sqrt(abs(np.linalg.det(jacobian)))
    level = int(np.clip(np.floor(np.log2(max(scale, 1e-9)) + 0.25), 0, len(levels) - 1))
    texture = levels[level]
    texture_to_plane = np.diag([size_u / texture.shape[1], size_v / texture.shape[0], 1.0])
    texture_to_plane[:2, 2] = 0.5 * texture_to_plane[0, 0], 0.5 * texture_to_plane[1, 1]
    homography = plane_to_canvas @ texture_to_plane
    width, height = x1 - x0, y1 - y0
    patch = cv2.warpPerspective(
        texture,
        homography,
        (width, height),
        flags=interpolation,
        borderMode=cv2.BORDER_REPLICATE,
    )
    mask = np.zeros((height, width), dtype=np.uint8)
    vertices = np.round((projected - [x0, y0]) * 16).astype(np.int32)
    cv2.fillPoly(mask, [vertices], 255, lineType=cv2.LINE_8, shift=4)
    return x0, y0, patch, mask.astype(bool)


def _render_background(camera: Camera, room: Room, setup: Canvas) -> np.ndarray:
    canvas = np.full((setup.height, setup.width, 3), 128, dtype=np.uint8)
    center = camera.center

    # From inside the (convex) room no face hides another; far-to-near order covers a camera
    # outside it.
    def distance(plane: Plane) -> float:
        middle = plane.origin + 0.5 * (plane.size_u * plane.axis_u + plane.size_v * plane.axis_v)
        return -float(np.linalg.norm(middle - center))

    for plane in sorted(room.planes, key=distance):
        warped = warp_rectangle(
            plane.origin,
            plane.axis_u,
            plane.axis_v,
            (plane.size_u, plane.size_v),
            plane.levels,
            camera.R,
            camera.t,
            setup,
        )
        if warped is None:
            continue
        x0, y0, patch, mask = warped
        region = canvas[y0 : y0 + patch.shape[0], x0 : x0 + patch.shape[1]]
        np.copyto(region, patch, where=mask[..., None])
    return canvas


def background_for(camera: Camera, room: Room, setup: Canvas) -> np.ndarray:
    """The (canvas height, width, 3) uint8 canvas of ``room`` seen by ``camera``, cached by
    camera and room: copy it before drawing on it."""
    key = (
        camera.K.tobytes(),
        camera.dist.tobytes(),
        camera.R.tobytes(),
        camera.t.tobytes(),
        camera.width,
        camera.height,
        room,
    )
    return _lru_get(_BACKGROUND_CACHE, key, lambda: _render_background(camera, room, setup), 16)
