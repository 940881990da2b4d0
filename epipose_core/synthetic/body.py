"""The figure's body model: the 17 H36M joints dressed as spheres (a capsule per limb, a slab
for the torso, one sphere for the head), with colours that make joints and sides identifiable
and bent normals that shade each chain as one smooth shape."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..skeleton import HUMAN_PROPORTIONS

__all__ = ["BACK_COLOURS", "BODY_PART_COLOURS", "FRONT_COLOURS", "Spheres", "body_spheres", "unit"]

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
FRONT_COLOURS = np.array([front for front, _ in BODY_PART_COLOURS.values()], dtype=np.float32)
BACK_COLOURS = np.array([back for _, back in BODY_PART_COLOURS.values()], dtype=np.float32)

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


def unit(vector: np.ndarray) -> np.ndarray | None:
    """``vector`` scaled to length 1; None where its length is not finite or below 1e-9."""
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
class Spheres:
    """The figure as spheres.

    Attributes:
        centres: (N, 3) world centres; radii: (N,) metres.
        parts: (N,) index into BODY_PART_COLOURS.
        forward: (N, 3) the direction that separates a sphere's front and back colours (zero
            where they agree).
        axes: (N, 2, 3) two shape axes per sphere (zero when unused), and
        bounds: (N, 2, 3) how the normal's component along each is bent (see _FLAT).
    """

    centres: np.ndarray
    radii: np.ndarray
    parts: np.ndarray
    forward: np.ndarray
    axes: np.ndarray
    bounds: np.ndarray

    @classmethod
    def empty(cls) -> Spheres:
        """No spheres: the arrays above with N = 0."""
        return _SphereBuilder().stacked()


@dataclass
class _SphereBuilder:
    """Spheres added piece by piece: per field of :class:`Spheres`, one array per piece."""

    centres: list[np.ndarray] = field(default_factory=list)
    radii: list[np.ndarray] = field(default_factory=list)
    parts: list[np.ndarray] = field(default_factory=list)
    forward: list[np.ndarray] = field(default_factory=list)
    axes: list[np.ndarray] = field(default_factory=list)
    bounds: list[np.ndarray] = field(default_factory=list)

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
        axis = unit(end - start)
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

    def stacked(self) -> Spheres:
        if not self.radii:  # an empty piece gives the arrays their shapes
            self.add(np.zeros((0, 3)), np.zeros(0), "torso")
        names = ("centres", "radii", "parts", "forward", "axes", "bounds")
        return Spheres(*(np.concatenate(getattr(self, name)) for name in names))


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


def _add_torso(
    spheres: _SphereBuilder, joints: np.ndarray, forward: np.ndarray, scale: float
) -> None:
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


def body_spheres(joints: np.ndarray) -> Spheres:
    """The figure on (17, 3) world joints (NaN for missing) as spheres."""
    scale = _skeleton_scale(joints)
    finite = np.isfinite(joints).all(axis=1)
    spheres = _SphereBuilder()
    body_forward = None
    if finite[[0, 1, 4, 8, 11, 14]].all():
        across = (joints[4] - joints[1]) + (joints[11] - joints[14])  # right to left
        body_forward = unit(np.cross(across, joints[8] - joints[0]))
    for parent, child, parent_radius, child_radius, part in _LIMBS:
        if finite[parent] and finite[child]:
            spheres.add_capsule(
                joints[parent], joints[child], parent_radius * scale, child_radius * scale, part
            )
    for elbow, wrist, side in ((12, 13, "left"), (15, 16, "right")):
        direction = unit(joints[wrist] - joints[elbow]) if finite[[elbow, wrist]].all() else None
        if direction is not None:
            hand_end = joints[wrist] + 0.08 * scale * direction
            spheres.add_capsule(
                joints[wrist], hand_end, 0.036 * scale, 0.032 * scale, f"{side}_hand"
            )
    for knee, ankle, side in ((5, 6, "left"), (2, 3, "right")):
        shin = unit(joints[ankle] - joints[knee]) if finite[[knee, ankle]].all() else None
        if shin is None or body_forward is None:
            continue
        foot = unit(body_forward - (body_forward @ shin) * shin)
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
        axis = unit(joints[10] - joints[8])
        if axis is not None:
            face = None
            if finite[9]:
                nose = joints[9] - joints[8]
                face = unit(nose - (nose @ axis) * axis)
            centre = joints[10] - 0.85 * _HEAD_RADIUS * scale * axis
            spheres.add(
                centre, [_HEAD_RADIUS * scale], "head", face if face is not None else body_forward
            )
    return spheres.stacked()
