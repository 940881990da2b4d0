"""A fast synthetic renderer: a shaded, colour-coded person in a textured room, pure numpy/OpenCV.

It makes the images of synthetic multi-camera recordings that a pose network learns from. The
figure is built from the 17 H36M joints: every limb is a capsule (a chain of overlapping spheres),
the torso a slab of spheres between hips and shoulders, the head one sphere. The spheres are
z-buffered per pixel and Lambert-shaded with their normals, so limbs look round and occlusion is
right. Colours make joints and sides identifiable (see :data:`BODY_PART_COLOURS`): the person's
left side is blue, the right side red/orange, the lower segment of each limb darker than the
upper one, hands lighter; the torso is green, light in front and dark behind, and the head
shows a face in front and hair behind, so that the facing direction is visible too.

The room is a box (floor, four walls, ceiling) with procedural textures drawn from a seed; each
face is drawn with a plane homography (``cv2.warpPerspective``) after clipping it to the part in
front of the camera. Everything is rendered with an ideal pinhole camera on a canvas a little
larger than the image and then warped once through the camera's lens distortion, so the whole
image, background included, matches :meth:`Camera.project`: a joint lands on the pixel that
``camera.project`` gives for it. The background of a camera is cached (it does not move; the
last 16 camera poses are kept), so a recording costs about one person render per view.

The figure is always drawn over the room, without a depth test against it: keep the cameras
and the person inside the room (a camera outside sees the outside of a wall).

Conventions: world z up with the floor at z = 0, metres; images are (H, W, 3) uint8 BGR.
"""

from __future__ import annotations

import colorsys
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera import Camera
from .skeleton import H36M_JOINTS, HUMAN_PROPORTIONS

__all__ = [
    "BODY_PART_COLOURS",
    "Room",
    "render_room",
    "render_person_view",
    "render_views",
]

# Parts of the figure and their colours, BGR, as (front, back). Left limbs are blues, right
# limbs reds/oranges, the lower segment of each limb darker than the upper one so that knees and
# elbows show as colour edges. The torso is green, a hue of neither side and more saturated than
# any wall, light in front and dark behind; the head has a face in front and hair behind.
BODY_PART_COLOURS: dict[str, tuple[tuple[int, int, int], tuple[int, int, int]]] = {
    "torso": ((70, 215, 160), (70, 105, 30)),
    "neck": ((140, 170, 205), (140, 170, 205)),
    "head": ((150, 185, 230), (25, 40, 60)),  # face, hair
    "left_upper_arm": ((230, 100, 30), (230, 100, 30)),
    "left_forearm": ((150, 55, 15), (150, 55, 15)),
    "left_hand": ((255, 200, 130), (255, 200, 130)),
    "left_thigh": ((220, 160, 40), (220, 160, 40)),
    "left_shin": ((140, 85, 15), (140, 85, 15)),
    "left_foot": ((90, 45, 10), (90, 45, 10)),
    "right_upper_arm": ((30, 50, 230), (30, 50, 230)),
    "right_forearm": ((15, 25, 150), (15, 25, 150)),
    "right_hand": ((110, 175, 255), (110, 175, 255)),
    "right_thigh": ((20, 140, 240), (20, 140, 240)),
    "right_shin": ((10, 80, 150), (10, 80, 150)),
    "right_foot": ((5, 40, 90), (5, 40, 90)),
}
_PART_NAMES = tuple(BODY_PART_COLOURS)
_PART_INDEX = {name: index for index, name in enumerate(_PART_NAMES)}
_FRONT_COLOURS = np.array([front for front, _ in BODY_PART_COLOURS.values()], dtype=np.float32)
_BACK_COLOURS = np.array([back for _, back in BODY_PART_COLOURS.values()], dtype=np.float32)

# Capsules along the bones: (parent, child, radius at parent, radius at child, part), in metres
# for a person of _REFERENCE_STATURE; radii scale with the skeleton's size.
_REFERENCE_STATURE = 1.75
_LIMBS: tuple[tuple[int, int, float, float, str], ...] = (
    (1, 2, 0.080, 0.056, "right_thigh"),
    (2, 3, 0.052, 0.040, "right_shin"),
    (4, 5, 0.080, 0.056, "left_thigh"),
    (5, 6, 0.052, 0.040, "left_shin"),
    (14, 15, 0.052, 0.042, "right_upper_arm"),
    (15, 16, 0.040, 0.031, "right_forearm"),
    (11, 12, 0.052, 0.042, "left_upper_arm"),
    (12, 13, 0.040, 0.031, "left_forearm"),
    (8, 9, 0.052, 0.048, "neck"),
)
_HEAD_RADIUS = 0.11
_TORSO_RADIUS = (0.095, 0.085, 0.095)  # at the hips, the spine joint and the thorax
_TORSO_INSET = 0.72  # the slab's outer sphere centres, as a fraction of hip/shoulder half-width
_SPHERE_SPACING = 0.45  # sphere spacing along a capsule as a fraction of its radius
_NEAR = 0.05  # metres: geometry closer to the camera than this is not drawn
_MAX_PAIRS = 2_000_000  # sphere-pixel pairs per batch, which bounds the memory for close-ups

_DEFAULT_LIGHT = (0.35, 0.25, 1.0)  # world direction towards the light: above, a little aside


def _validate_camera(camera: Camera) -> None:
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be an epipose_core.camera.Camera, got {type(camera)}")
    if camera.width <= 0 or camera.height <= 0:
        raise ValueError(
            f"camera {camera.name!r} has no image size ({camera.width}x{camera.height}); "
            "the renderer needs width and height"
        )


# --- the room ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Plane:
    """A textured rectangle: world point ``origin + u * axis_u + v * axis_v`` for u in
    [0, size_u], v in [0, size_v] shows the texture at column u, row v (scaled to its size)."""

    name: str
    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    size_u: float
    size_v: float
    levels: tuple[np.ndarray, ...]  # (h, w, 3) uint8 BGR mip levels, each half the previous


def _muted_colour(
    rng: np.random.Generator,
    saturation: tuple[float, float] = (0.08, 0.4),
    value: tuple[float, float] = (0.45, 0.85),
) -> np.ndarray:
    """(3,) RGB in [0, 1]: muted colours keep the saturated figure distinct from the room."""
    hue = rng.random()
    return np.array(colorsys.hsv_to_rgb(hue, rng.uniform(*saturation), rng.uniform(*value)))


def _noise(rng: np.random.Generator, height: int, width: int, cell_px: float) -> np.ndarray:
    """(height, width) float32 smooth noise of unit scale with features about cell_px wide."""
    grid = rng.standard_normal(
        (max(2, int(height / cell_px) + 2), max(2, int(width / cell_px) + 2))
    ).astype(np.float32)
    return cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)


def _grain(rng: np.random.Generator, height: int, width: int, ppm: float) -> np.ndarray:
    """Brightness variation at a few scales (metres to centimetres). Kept mostly low-frequency:
    the images are JPEG-compressed into committed bags, and fine grain costs bytes."""
    return (
        0.06 * _noise(rng, height, width, 1.5 * ppm)
        + 0.04 * _noise(rng, height, width, 0.3 * ppm)
        + 0.015 * _noise(rng, height, width, 0.06 * ppm)
    )


def _floor_texture(rng: np.random.Generator, size_px: int, ppm: float) -> np.ndarray:
    coordinates = (np.arange(size_px) + 0.5) / ppm
    tile = rng.choice([0.4, 0.5, 0.6, 0.8])
    index = (coordinates // tile).astype(int)
    first = _muted_colour(rng, (0.1, 0.45), (0.5, 0.75))
    second = np.clip(first * rng.uniform(0.65, 0.85) + rng.normal(0, 0.04, 3), 0, 1)
    checker = ((index[:, None] + index[None, :]) % 2 == 0)[..., None]
    image = np.where(checker, first, second).astype(np.float32)
    per_tile = rng.normal(0, 0.05, size=(index.max() + 1,) * 2)[index[:, None], index[None, :]]
    image *= (1 + per_tile + _grain(rng, size_px, size_px, ppm))[..., None]
    grout = (coordinates % tile) < 0.02
    image[grout] *= 0.55
    image[:, grout] *= 0.55
    # A rug somewhere near the middle breaks the regularity of the tiles.
    centre = size_px / 2 + rng.uniform(-1.0, 1.0, 2) * ppm
    half = rng.uniform([0.6, 0.4], [1.3, 0.9]) * ppm
    x0, y0 = (centre - half).astype(int)
    x1, y1 = (centre + half).astype(int)
    rug = _muted_colour(rng, (0.3, 0.6), (0.35, 0.7))
    border = np.clip(rug * 0.5 + 0.3, 0, 1)
    cv2.rectangle(image, (x0, y0), (x1, y1), border.tolist(), -1)
    inset = int(0.08 * ppm)
    cv2.rectangle(image, (x0 + inset, y0 + inset), (x1 - inset, y1 - inset), rug.tolist(), -1)
    stripe = max(2, int(rng.uniform(0.08, 0.2) * ppm))
    for x in range(x0 + 2 * inset, x1 - 2 * inset, 2 * stripe):
        end = min(x + stripe, x1 - 2 * inset)
        image[y0 + 2 * inset : y1 - 2 * inset, x:end] *= 0.8
    return image


def _wall_texture(
    rng: np.random.Generator, width: int, height: int, ppm: float, with_door: bool
) -> np.ndarray:
    base = _muted_colour(rng)
    other = _muted_colour(rng)
    image = np.empty((height, width, 3), dtype=np.float32)
    image[:] = base
    pattern = rng.choice(["stripes", "blotches", "bricks", "panels"])
    if pattern == "stripes":
        period = rng.uniform(0.2, 0.6) * ppm
        columns = (np.arange(width) % period) < period * rng.uniform(0.3, 0.6)
        image[:, columns] = 0.6 * base + 0.4 * other
    elif pattern == "blotches":
        for _ in range(int(rng.integers(25, 60))):
            centre = (int(rng.uniform(0, width)), int(rng.uniform(0, height)))
            axes = (int(rng.uniform(0.05, 0.4) * ppm), int(rng.uniform(0.05, 0.3) * ppm))
            colour = np.clip(base + rng.normal(0, 0.12, 3), 0, 1)
            cv2.ellipse(image, centre, axes, rng.uniform(0, 180), 0, 360, colour.tolist(), -1)
        image = cv2.GaussianBlur(image, (0, 0), 0.02 * ppm)
    elif pattern == "bricks":
        brick_w, brick_h = rng.uniform(0.3, 0.5) * ppm, rng.uniform(0.12, 0.2) * ppm
        rows = (np.arange(height) / brick_h).astype(int)
        for row in range(rows.max() + 1):
            band = rows == row
            shift = 0.5 * brick_w * (row % 2)
            columns = ((np.arange(width) + shift) / brick_w).astype(int)
            shade = 1 + rng.normal(0, 0.07, columns.max() + 1)[columns]
            image[band] *= shade[None, :, None]
            mortar = ((np.arange(width) + shift) % brick_w) < 0.02 * ppm
            image[np.ix_(band, mortar)] = 0.8 * other + 0.2
        image[(np.arange(height) % brick_h) < 0.02 * ppm] = 0.8 * other + 0.2
    else:  # panels: a wainscot below 1 m and framed panels above it
        wainscot = int(height - 1.0 * ppm)
        image[wainscot:] = other
        panel = rng.uniform(0.6, 1.2) * ppm
        for x in np.arange(0.1 * ppm, width - panel, panel + 0.1 * ppm):
            cv2.rectangle(
                image,
                (int(x), int(0.3 * ppm)),
                (int(x + panel), wainscot - int(0.2 * ppm)),
                (0.8 * base).tolist(),
                max(1, int(0.03 * ppm)),
            )
    # Pictures, maybe a door, and a baseboard: objects that give walls structure and scale.
    for _ in range(int(rng.integers(1, 4))):
        w, h = rng.uniform(0.4, 1.2) * ppm, rng.uniform(0.3, 0.9) * ppm
        x, y = rng.uniform(0, width - w), rng.uniform(0.3 * ppm, height - h - 1.0 * ppm)
        corner, far = (int(x), int(y)), (int(x + w), int(y + h))
        cv2.rectangle(image, corner, far, (0.15, 0.12, 0.1), -1)
        inner_a, inner_b = (corner[0] + 4, corner[1] + 4), (far[0] - 4, far[1] - 4)
        cv2.rectangle(image, inner_a, inner_b, _muted_colour(rng, (0.2, 0.7)).tolist(), -1)
        blob_centre = (int(x + w * rng.uniform(0.3, 0.7)), int(y + h * rng.uniform(0.3, 0.7)))
        axes = (int(w * 0.25), int(h * 0.2))
        colour = _muted_colour(rng, (0.3, 0.8)).tolist()
        cv2.ellipse(image, blob_centre, axes, rng.uniform(0, 180), 0, 360, colour, -1)
    if with_door:
        x = int(rng.uniform(0.5 * ppm, width - 1.5 * ppm))
        top = max(0, int(height - 2.1 * ppm))
        door = _muted_colour(rng, (0.2, 0.5), (0.25, 0.45))
        cv2.rectangle(image, (x, top), (x + int(0.9 * ppm), height), door.tolist(), -1)
        handle = (x + int(0.78 * ppm), int(height - 1.0 * ppm))
        cv2.circle(image, handle, max(2, int(0.03 * ppm)), (0.85, 0.85, 0.8), -1)
    image[max(0, height - int(0.1 * ppm)) :] = 0.35 * base
    image *= (1 + _grain(rng, height, width, ppm))[..., None]
    return image


def _ceiling_texture(rng: np.random.Generator, size_px: int, ppm: float) -> np.ndarray:
    base = _muted_colour(rng, (0.0, 0.1), (0.75, 0.9))
    image = np.empty((size_px, size_px, 3), dtype=np.float32)
    image[:] = base
    panel = 0.6 * ppm
    lines = (np.arange(size_px) % panel) < 0.02 * ppm
    image[lines] *= 0.7
    image[:, lines] *= 0.7
    for _ in range(int(rng.integers(2, 6))):
        x, y = (rng.integers(0, int(size_px / panel), 2) * panel).astype(int)
        cv2.rectangle(
            image, (x + 2, y + 2), (x + int(panel) - 2, y + int(panel) - 2), (1,) * 3, -1
        )
    image *= (1 + 0.5 * _grain(rng, size_px, size_px, ppm))[..., None]
    return image


def _to_levels(image_rgb: np.ndarray, n_levels: int = 4) -> tuple[np.ndarray, ...]:
    """Float RGB in [0, 1] -> uint8 BGR mip levels, so that far planes are not aliased."""
    bgr = np.clip(image_rgb[..., ::-1] * 255 + 0.5, 0, 255).astype(np.uint8)
    levels = [np.ascontiguousarray(bgr)]
    while len(levels) < n_levels and min(levels[-1].shape[:2]) >= 16:
        levels.append(cv2.pyrDown(levels[-1]))
    return tuple(levels)


@dataclass(frozen=True)
class Room:
    """A box-shaped room with procedural textures, its floor at z = 0 centred on the origin.

    Attributes:
        half_size: half the side of the square floor in metres (walls at x, y = +-half_size).
        wall_height: height of the walls (and of the ceiling) in metres.
        seed: textures and colours are drawn from this seed; the same seed, the same room.
        pixels_per_metre: texture resolution.
    """

    half_size: float = 5.0
    wall_height: float = 3.0
    seed: int = 0
    pixels_per_metre: float = 64.0
    planes: tuple[_Plane, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if not (np.isfinite(self.half_size) and self.half_size > 0):
            raise ValueError(
                f"half_size must be a positive number of metres, got {self.half_size}"
            )
        if not (np.isfinite(self.wall_height) and self.wall_height > 0):
            raise ValueError(
                f"wall_height must be a positive number of metres, got {self.wall_height}"
            )
        if not (np.isfinite(self.pixels_per_metre) and self.pixels_per_metre > 0):
            raise ValueError(f"pixels_per_metre must be positive, got {self.pixels_per_metre}")
        side_px = round(2 * self.half_size * self.pixels_per_metre)
        if not 16 <= side_px <= 8192:
            raise ValueError(
                f"a floor texture of {side_px} px (2 * half_size * pixels_per_metre) is outside "
                "16..8192 px; change half_size or pixels_per_metre"
            )
        object.__setattr__(self, "planes", self._make_planes(side_px))

    def _make_planes(self, side_px: int) -> tuple[_Plane, ...]:
        rng = np.random.default_rng(self.seed)
        ppm, half, height = self.pixels_per_metre, float(self.half_size), float(self.wall_height)
        height_px = max(16, round(height * ppm))
        up = np.array([0.0, 0.0, 1.0])
        floor = _Plane(
            "floor",
            np.array([-half, -half, 0.0]),
            np.array([1.0, 0, 0]),
            np.array([0, 1.0, 0]),
            2 * half,
            2 * half,
            _to_levels(_floor_texture(rng, side_px, ppm)),
        )
        planes = [floor]
        door_wall = int(rng.integers(4))
        for index, outward in enumerate(([0.0, 1, 0], [1.0, 0, 0], [0.0, -1, 0], [-1.0, 0, 0])):
            outward = np.array(outward)
            # Seen from inside, u runs to the viewer's right and v down, so nothing is mirrored.
            right = np.cross(outward, up)
            texture = _wall_texture(rng, side_px, height_px, ppm, with_door=index == door_wall)
            planes.append(
                _Plane(
                    f"wall{index}",
                    half * outward - half * right + height * up,
                    right,
                    -up,
                    2 * half,
                    height,
                    _to_levels(texture),
                )
            )
        ceiling = _Plane(
            "ceiling",
            np.array([-half, half, height]),
            np.array([1.0, 0, 0]),
            np.array([0, -1.0, 0]),
            2 * half,
            2 * half,
            _to_levels(_ceiling_texture(rng, side_px, ppm)),
        )
        planes.append(ceiling)
        return tuple(planes)


_DEFAULT_ROOM: Room | None = None


def _default_room() -> Room:
    global _DEFAULT_ROOM
    if _DEFAULT_ROOM is None:
        _DEFAULT_ROOM = Room()
    return _DEFAULT_ROOM


# --- the pinhole canvas and the lens distortion --------------------------------------------


@dataclass(frozen=True)
class _Canvas:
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


def _make_canvas(camera: Camera) -> _Canvas:
    width, height = camera.width, camera.height
    if camera.dist.size == 0 or not np.any(camera.dist):
        return _Canvas(camera.K, width, height, None, None)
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
    return _Canvas(K, int(high[0] - low[0]), int(high[1] - low[1]), map1, map2)


def _canvas_for(camera: Camera) -> _Canvas:
    key = (camera.K.tobytes(), camera.dist.tobytes(), camera.width, camera.height)
    return _lru_get(_CANVAS_CACHE, key, lambda: _make_canvas(camera), 32)


def _to_image(canvas: np.ndarray, setup: _Canvas) -> np.ndarray:
    if setup.map1 is None:
        return canvas
    return cv2.remap(
        canvas, setup.map1, setup.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )


# --- drawing planes ------------------------------------------------------------------------


def _clip_planes(setup: _Canvas) -> list[tuple[np.ndarray, float]]:
    """Half-spaces (normal, offset), n . p + offset >= 0 in the camera frame, of the canvas's
    view frustum (one pixel of margin) and of the near plane."""
    K, e_z = setup.K, np.array([0.0, 0.0, 1.0])
    return [
        (e_z, -_NEAR),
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


def _warp_rectangle(
    origin: np.ndarray,
    axis_u: np.ndarray,
    axis_v: np.ndarray,
    size: tuple[float, float],
    levels: Sequence[np.ndarray],
    R: np.ndarray,
    t: np.ndarray,
    setup: _Canvas,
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


def _render_background(camera: Camera, room: Room, setup: _Canvas) -> np.ndarray:
    canvas = np.full((setup.height, setup.width, 3), 128, dtype=np.uint8)
    center = camera.center

    # From inside the (convex) room no face hides another; far-to-near order covers a camera
    # outside it.
    def distance(plane: _Plane) -> float:
        middle = plane.origin + 0.5 * (plane.size_u * plane.axis_u + plane.size_v * plane.axis_v)
        return -float(np.linalg.norm(middle - center))

    for plane in sorted(room.planes, key=distance):
        warped = _warp_rectangle(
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


def _background_for(camera: Camera, room: Room, setup: _Canvas) -> np.ndarray:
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


# --- the figure ----------------------------------------------------------------------------


def _unit(vector: np.ndarray) -> np.ndarray | None:
    norm = np.linalg.norm(vector)
    return vector / norm if np.isfinite(norm) and norm > 1e-9 else None


# How a sphere's normal is bent along its shape axes, as (offset, gain for a negative component,
# gain for a positive one): the component c becomes offset + gain * c. Spheres in a chain would
# each shade as a ball and show a rib at every seam; along a capsule's axis the interior spheres
# keep no component and the end spheres only the outward one, so that the chain shades as one
# smooth cylinder with round ends.
_FREE, _FLAT = (0.0, 1.0, 1.0), (0.0, 0.0, 0.0)
_LOW_END, _HIGH_END = (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
_TORSO_CURVE = 0.55  # the sideways normal component at the torso slab's outer sphere centres


def _end_bounds(count: int) -> np.ndarray:
    """(count, 3) normal bending along a chain of ``count`` spheres: flat inside, round ends."""
    bounds = np.tile(_FLAT, (count, 1))
    bounds[0], bounds[-1] = _LOW_END, _HIGH_END
    return bounds


@dataclass
class _Spheres:
    """The figure as spheres.

    Attributes:
        centres: (N, 3) world centres; radii: (N,) metres.
        parts: (N,) index into BODY_PART_COLOURS.
        forward: (N, 3) the direction that separates a sphere's front and back colours (zero
            where they agree).
        axes: (N, 2, 3) two shape axes per sphere (zero when unused), and
        bounds: (N, 2, 3) how the normal's component along each is bent (see _FLAT).
    """

    centres: list | np.ndarray = field(default_factory=list)
    radii: list | np.ndarray = field(default_factory=list)
    parts: list | np.ndarray = field(default_factory=list)
    forward: list | np.ndarray = field(default_factory=list)
    axes: list | np.ndarray = field(default_factory=list)
    bounds: list | np.ndarray = field(default_factory=list)

    def add(self, centres, radii, part: str, forward=None, axes=None, bounds=None) -> None:
        count = len(radii)
        self.centres.append(np.asarray(centres, dtype=float).reshape(count, 3))
        self.radii.append(np.asarray(radii, dtype=float))
        self.parts.append(np.full(count, _PART_INDEX[part]))
        self.forward.append(
            np.broadcast_to(np.zeros(3) if forward is None else forward, (count, 3))
        )
        self.axes.append(np.zeros((count, 2, 3)) if axes is None else axes)
        self.bounds.append(np.tile(_FREE, (count, 2, 1)) if bounds is None else bounds)

    def add_capsule(self, start, end, start_radius, end_radius, part: str) -> None:
        """A chain of spheres from start to end, overlapping enough to look smooth."""
        axis = _unit(end - start)
        if axis is None:
            return
        length = np.linalg.norm(end - start)
        spacing = _SPHERE_SPACING * min(start_radius, end_radius)
        count = max(2, int(np.ceil(length / spacing)) + 1)
        steps = np.linspace(0.0, 1.0, count)
        axes = np.zeros((count, 2, 3))
        axes[:, 0] = axis
        bounds = np.tile(_FREE, (count, 2, 1))
        bounds[:, 0] = _end_bounds(count)
        centres = start + steps[:, None] * (end - start)
        radii = start_radius + steps * (end_radius - start_radius)
        self.add(centres, radii, part, axes=axes, bounds=bounds)

    def stacked(self) -> _Spheres:
        if not self.radii:  # an empty piece gives the arrays their shapes
            self.add(np.zeros((0, 3)), np.zeros(0), "torso")
        names = ("centres", "radii", "parts", "forward", "axes", "bounds")
        return _Spheres(*(np.concatenate(getattr(self, name)) for name in names))


def _skeleton_scale(joints: np.ndarray) -> float:
    """Size of this skeleton relative to the reference person, from its finite bones."""
    fractions, lengths = [], []
    for (parent, child), fraction in HUMAN_PROPORTIONS.items():
        length = np.linalg.norm(joints[child] - joints[parent])
        if np.isfinite(length):
            fractions.append(fraction)
            lengths.append(length)
    if not lengths:
        return 1.0
    return float(np.clip(sum(lengths) / sum(fractions) / _REFERENCE_STATURE, 0.3, 3.0))


def _add_torso(spheres: _Spheres, joints: np.ndarray, forward: np.ndarray, scale: float) -> None:
    """A slab of spheres spanning hips to shoulders, bent along pelvis - spine - thorax, shaded
    as one smooth body: curved across, straight along the spine, round at the top and bottom."""
    finite = np.isfinite(joints).all(axis=1)
    spine = joints[7] if finite[7] else 0.5 * (joints[0] + joints[8])
    rows = np.linspace(0.0, 1.0, 11)
    lower = rows < 0.5
    weight = np.where(lower, 2 * rows, 2 * rows - 1)[:, None]
    middle = np.where(
        lower[:, None],
        (1 - weight) * joints[0] + weight * spine,
        (1 - weight) * spine + weight * joints[8],
    )
    half_width = 0.5 * (
        (1 - rows[:, None]) * (joints[4] - joints[1]) + rows[:, None] * (joints[11] - joints[14])
    )
    across = np.linspace(-_TORSO_INSET, _TORSO_INSET, 7)
    n_rows, n_across = len(rows), len(across)
    centres = middle[:, None, :] + across[None, :, None] * half_width[:, None, :]
    radii = np.repeat(np.interp(rows, [0.0, 0.5, 1.0], _TORSO_RADIUS) * scale, n_across)
    up = np.gradient(middle, axis=0)
    up /= np.maximum(np.linalg.norm(up, axis=1, keepdims=True), 1e-9)
    sideways = half_width / np.maximum(np.linalg.norm(half_width, axis=1, keepdims=True), 1e-9)
    axes = np.stack([np.repeat(up, n_across, axis=0), np.repeat(sideways, n_across, axis=0)], 1)
    # Across the slab the normal turns steadily from one side to the other, like a wide
    # cylinder's, each column taking its share; the outer columns turn on to fully sideways.
    width = np.linalg.norm(half_width, axis=1)
    gain = (
        _TORSO_CURVE
        * radii.reshape(n_rows, n_across)
        / np.maximum(_TORSO_INSET * width[:, None], 1e-9)
    )
    sideways_bounds = np.stack(
        [np.broadcast_to(_TORSO_CURVE * across / _TORSO_INSET, gain.shape), gain, gain], -1
    )
    sideways_bounds[:, 0, 1] = 1 - _TORSO_CURVE
    sideways_bounds[:, -1, 2] = 1 - _TORSO_CURVE
    bounds = np.stack(
        [np.repeat(_end_bounds(n_rows), n_across, axis=0), sideways_bounds.reshape(-1, 3)], 1
    )
    spheres.add(centres.reshape(-1, 3), radii, "torso", forward, axes, bounds)


def _body_spheres(joints: np.ndarray) -> _Spheres:
    """The figure on (17, 3) world joints (NaN for missing) as spheres."""
    scale = _skeleton_scale(joints)
    finite = np.isfinite(joints).all(axis=1)
    spheres = _Spheres()
    body_forward = None
    if finite[[0, 1, 4, 8, 11, 14]].all():
        across = (joints[4] - joints[1]) + (joints[11] - joints[14])  # right to left
        body_forward = _unit(np.cross(across, joints[8] - joints[0]))
    for parent, child, parent_radius, child_radius, part in _LIMBS:
        if finite[parent] and finite[child]:
            spheres.add_capsule(
                joints[parent], joints[child], parent_radius * scale, child_radius * scale, part
            )
    for elbow, wrist, side in ((12, 13, "left"), (15, 16, "right")):
        direction = _unit(joints[wrist] - joints[elbow]) if finite[[elbow, wrist]].all() else None
        if direction is not None:
            hand_end = joints[wrist] + 0.08 * scale * direction
            spheres.add_capsule(
                joints[wrist], hand_end, 0.036 * scale, 0.032 * scale, f"{side}_hand"
            )
    for knee, ankle, side in ((5, 6, "left"), (2, 3, "right")):
        shin = _unit(joints[ankle] - joints[knee]) if finite[[knee, ankle]].all() else None
        if shin is None or body_forward is None:
            continue
        foot = _unit(body_forward - (body_forward @ shin) * shin)
        if foot is not None:
            heel = joints[ankle] + 0.02 * scale * shin
            spheres.add_capsule(
                heel, heel + 0.15 * scale * foot, 0.042 * scale, 0.036 * scale, f"{side}_foot"
            )
    if body_forward is not None:
        _add_torso(spheres, joints, body_forward, scale)
    elif finite[0] and finite[8]:
        spheres.add_capsule(
            joints[0], joints[8], _TORSO_RADIUS[0] * scale, _TORSO_RADIUS[2] * scale, "torso"
        )
    # Head: a sphere just under the head-top joint (which it covers, so that the joint's pixel
    # shows the head); its face points where the nose does.
    if finite[8] and finite[10]:
        axis = _unit(joints[10] - joints[8])
        if axis is not None:
            face = None
            if finite[9]:
                nose = joints[9] - joints[8]
                face = _unit(nose - (nose @ axis) * axis)
            centre = joints[10] - 0.85 * _HEAD_RADIUS * scale * axis
            spheres.add(
                centre, [_HEAD_RADIUS * scale], "head", face if face is not None else body_forward
            )
    return spheres.stacked()


def _draw_spheres(
    canvas: np.ndarray, setup: _Canvas, camera: Camera, spheres: _Spheres, light: np.ndarray
) -> None:
    """Z-buffer and shade the spheres into the canvas, in place."""
    in_camera = camera.to_camera_frame(spheres.centres)
    depth = in_camera[:, 2]
    keep = np.isfinite(in_camera).all(axis=1) & (depth - spheres.radii > _NEAR)
    K = setup.K
    focal = 0.5 * (K[0, 0] + K[1, 1])
    x = in_camera[keep, 0] / depth[keep]
    y = in_camera[keep, 1] / depth[keep]
    u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
    v = K[1, 1] * y + K[1, 2]
    radius_px = focal * spheres.radii[keep] / depth[keep]  # a sphere's outline, to first order
    x0 = np.maximum(np.ceil(u - radius_px), 0).astype(np.int64)
    x1 = np.minimum(np.floor(u + radius_px), setup.width - 1).astype(np.int64)
    y0 = np.maximum(np.ceil(v - radius_px), 0).astype(np.int64)
    y1 = np.minimum(np.floor(v + radius_px), setup.height - 1).astype(np.int64)
    box_w, box_h = x1 - x0 + 1, y1 - y0 + 1
    on_canvas = (box_w > 0) & (box_h > 0)
    if not on_canvas.any():
        return
    index = np.flatnonzero(keep)[on_canvas]
    u, v, radius_px = (a[on_canvas].astype(np.float32) for a in (u, v, radius_px))
    x0, y0, box_w, box_h = x0[on_canvas], y0[on_canvas], box_w[on_canvas], box_h[on_canvas]
    sphere_depth = depth[index].astype(np.float32)
    sphere_radius = spheres.radii[index].astype(np.float32)
    # Per-sphere colours and directions in the camera frame, the inputs of the shading.
    front = _FRONT_COLOURS[spheres.parts[index]]
    back = _BACK_COLOURS[spheres.parts[index]]
    forward = (spheres.forward[index] @ camera.R.T).astype(np.float32)
    axes = (spheres.axes[index] @ camera.R.T).astype(np.float32)
    bounds = spheres.bounds[index].astype(np.float32)
    light_camera = (camera.R @ light).astype(np.float32)

    zbuffer = np.full(setup.width * setup.height, np.inf, dtype=np.float32)
    flat_canvas = canvas.reshape(-1, 3)
    counts = box_w * box_h
    ends = np.cumsum(counts)
    start = 0
    while start < len(counts):
        # Batches of spheres bound the memory when the person is close to the camera; a later
        # batch overwrites a pixel only where it is nearer than everything drawn before.
        base = ends[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(ends, base + _MAX_PAIRS, side="right")))
        batch = np.arange(start, stop)
        batch_counts = counts[batch]
        sphere = np.repeat(batch, batch_counts)
        offsets = np.arange(batch_counts.sum()) - np.repeat(
            ends[batch] - batch_counts - base, batch_counts
        )
        width = box_w[sphere]
        px = x0[sphere] + offsets % width
        py = y0[sphere] + offsets // width
        # float32 throughout: z must compare equal to the float32 z-buffer it was stored in.
        dx = px.astype(np.float32) - u[sphere]
        dy = py.astype(np.float32) - v[sphere]
        radius = radius_px[sphere]
        rho2 = (dx * dx + dy * dy) / (radius * radius)
        inside = rho2 < 1.0
        sphere, px, py, dx, dy, radius, rho2 = (
            a[inside] for a in (sphere, px, py, dx, dy, radius, rho2)
        )
        facing = np.sqrt(1.0 - rho2)  # -z of the normal: how much the surface faces the camera
        z = sphere_depth[sphere] - sphere_radius[sphere] * facing
        pixel = py * setup.width + px
        np.minimum.at(zbuffer, pixel, z)
        won = z <= zbuffer[pixel]
        sphere, pixel = sphere[won], pixel[won]
        normal = np.stack([dx[won] / radius[won], dy[won] / radius[won], -facing[won]], axis=1)
        for k in range(2):
            axis = axes[sphere, k]
            component = np.einsum("ij,ij->i", normal, axis)
            bend = bounds[sphere, k]
            gain = np.where(component < 0, bend[:, 1], bend[:, 2])
            normal += (bend[:, 0] + (gain - 1) * component)[:, None] * axis
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-6)
        lambert = np.maximum(normal @ light_camera, 0.0)
        brightness = 0.25 + 0.55 * lambert + 0.3 * np.maximum(-normal[:, 2], 0.0)
        in_front = np.einsum("ij,ij->i", normal, forward[sphere]) >= 0.0
        colour = np.where(in_front[:, None], front[sphere], back[sphere])
        flat_canvas[pixel] = np.clip(colour * brightness[:, None], 0, 255).astype(np.uint8)
        start = stop


def _draw_shadow(
    canvas: np.ndarray,
    setup: _Canvas,
    camera: Camera,
    centres: np.ndarray,
    radii: np.ndarray,
    room: Room,
    light: np.ndarray,
) -> None:
    """Darken the floor under the figure with a soft shadow cast along the light, in place."""
    above = np.isfinite(centres).all(axis=1) & (centres[:, 2] > 0)
    if not above.any() or light[2] <= 1e-6:
        return
    centres, radii = centres[above], radii[above]
    on_floor = centres[:, :2] - (centres[:, 2:] / light[2]) * light[:2]
    ppm = 40.0  # shadow map resolution, pixels per metre: it is blurred anyway
    margin = 0.3
    low = np.maximum(on_floor.min(axis=0) - margin, -room.half_size)
    high = np.minimum(on_floor.max(axis=0) + margin, room.half_size)
    if np.any(high - low <= 0):
        return
    size_px = np.ceil((high - low) * ppm).astype(int)
    shadow = np.zeros((size_px[1], size_px[0]), dtype=np.uint8)
    points = np.round((on_floor - low) * ppm * 16).astype(np.int64)
    # Higher parts cast fainter shadows (the light is not a point), the feet the darkest.
    strength = np.clip(230 - 60 * centres[:, 2], 60, 230).astype(int)
    for point, radius, value in zip(points, radii * ppm * 16, strength):
        cv2.circle(
            shadow, (int(point[0]), int(point[1])), int(radius), int(value), -1, cv2.LINE_8, 4
        )
    shadow = cv2.GaussianBlur(shadow, (0, 0), 0.06 * ppm)
    origin = np.array([low[0], low[1], 0.0])
    warped = _warp_rectangle(
        origin,
        np.array([1.0, 0, 0]),
        np.array([0, 1.0, 0]),
        tuple(size_px / ppm),
        [shadow],
        camera.R,
        camera.t,
        setup,
    )
    if warped is None:
        return
    x0, y0, patch, mask = warped
    region = canvas[y0 : y0 + patch.shape[0], x0 : x0 + patch.shape[1]]
    darkening = 1.0 - (0.6 / 255.0) * np.where(mask, patch, 0).astype(np.float32)
    region[:] = (region * darkening[..., None]).astype(np.uint8)


def _validate_joints(joints3d) -> np.ndarray:
    joints = np.asarray(joints3d, dtype=float)
    if joints.shape != (len(H36M_JOINTS), 3):
        raise ValueError(
            f"joints3d must be (17, 3) H36M joints of one frame in world metres, got shape "
            f"{joints.shape}"
        )
    return joints


def render_room(camera: Camera, room: Room | None = None) -> np.ndarray:
    """The empty room as ``camera`` sees it.

    Args:
        camera: a calibrated camera with its image size set.
        room: the room; the default :class:`Room` when None.

    Returns:
        (H, W, 3) uint8 BGR image, H and W the camera's height and width.
    """
    _validate_camera(camera)
    room = _default_room() if room is None else room
    setup = _canvas_for(camera)
    return _to_image(_background_for(camera, room, setup).copy(), setup)


def render_person_view(
    camera: Camera,
    joints3d: np.ndarray,
    room: Room | None = None,
    *,
    shadow: bool = True,
    light_direction=_DEFAULT_LIGHT,
) -> np.ndarray:
    """A person-like figure on the 17 joints of one frame, in the room, seen by ``camera``.

    Args:
        camera: a calibrated camera with its image size set; its distortion is applied to the
            whole image, so each joint lands on ``camera.project(joint)``.
        joints3d: (17, 3) H36M joints in world metres (z up), NaN for missing ones: bones with a
            missing end are left out, as are parts behind the camera or outside the image.
        room: the room; the default :class:`Room` when None.
        shadow: draw a soft shadow of the figure on the floor.
        light_direction: (3,) world direction towards the light, for shading and the shadow.

    Returns:
        (H, W, 3) uint8 BGR image, H and W the camera's height and width.
    """
    _validate_camera(camera)
    joints = _validate_joints(joints3d)
    light = np.asarray(light_direction, dtype=float)
    if light.shape != (3,) or _unit(light) is None:
        raise ValueError(f"light_direction must be a non-zero (3,) vector, got {light.tolist()}")
    light = _unit(light)
    room = _default_room() if room is None else room
    setup = _canvas_for(camera)
    canvas = _background_for(camera, room, setup).copy()
    spheres = _body_spheres(joints)
    if len(spheres.radii):
        if shadow:
            _draw_shadow(canvas, setup, camera, spheres.centres, spheres.radii, room, light)
        _draw_spheres(canvas, setup, camera, spheres, light)
    return _to_image(canvas, setup)


def render_views(
    cameras: Sequence[Camera], joints3d: np.ndarray, room: Room | None = None, **options
) -> list[np.ndarray]:
    """One frame seen by every camera.

    Args:
        cameras: C cameras.
        joints3d: (17, 3) H36M joints in world metres.
        room, options: as for :func:`render_person_view`.

    Returns:
        C (H_c, W_c, 3) uint8 BGR images.
    """
    joints = _validate_joints(joints3d)
    return [render_person_view(camera, joints, room, **options) for camera in cameras]
