"""The room of the renderer: a box (floor, four walls, ceiling) with procedural textures from a
seed. World z up, the floor at z = 0, metres."""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = ["Plane", "Room", "default_room"]


@dataclass(frozen=True)
class Plane:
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
    image: np.ndarray = np.empty((height, width, 3), dtype=np.float32)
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
    planes: tuple[Plane, ...] = field(init=False, repr=False, compare=False)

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

    def _make_planes(self, side_px: int) -> tuple[Plane, ...]:
        rng = np.random.default_rng(self.seed)
        ppm, half, height = self.pixels_per_metre, float(self.half_size), float(self.wall_height)
        height_px = max(16, round(height * ppm))
        up = np.array([0.0, 0.0, 1.0])
        floor = Plane(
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
        for index, direction in enumerate(([0.0, 1, 0], [1.0, 0, 0], [0.0, -1, 0], [-1.0, 0, 0])):
            outward = np.array(direction)
            # Seen from inside, u runs to the viewer's right and v down, so nothing is mirrored.
            right = np.cross(outward, up)
            texture = _wall_texture(rng, side_px, height_px, ppm, with_door=index == door_wall)
            planes.append(
                Plane(
                    f"wall{index}",
                    half * outward - half * right + height * up,
                    right,
                    -up,
                    2 * half,
                    height,
                    _to_levels(texture),
                )
            )
        ceiling = Plane(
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


def default_room() -> Room:
    """The default :class:`Room`, built on first use and shared."""
    global _DEFAULT_ROOM
    if _DEFAULT_ROOM is None:
        _DEFAULT_ROOM = Room()
    return _DEFAULT_ROOM
