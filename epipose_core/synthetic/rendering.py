"""A fast synthetic renderer: a shaded, colour-coded person in a textured room, pure numpy/OpenCV.

It makes the images of synthetic multi-camera recordings that a pose network learns from. The
figure is built from the 17 H36M joints: every limb is a capsule (a chain of overlapping spheres),
the torso a slab of spheres between hips and shoulders, the head one sphere. The spheres are
z-buffered per pixel and Lambert-shaded with their normals, so limbs look round and occlusion is
right, between people too (:func:`render_people_view` z-buffers everyone's spheres together).
Colours make joints and sides identifiable (see :data:`BODY_PART_COLOURS`): the person's left
side is blue, the right side red/orange, the lower segment of each limb darker than the upper
one, hands lighter; the torso is green, light in front and dark behind, and the head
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

from collections.abc import Sequence
from dataclasses import fields

import cv2
import numpy as np

from ..cameras.camera import Camera
from ..skeleton import H36M_JOINTS
from .body import BACK_COLOURS, FRONT_COLOURS, Spheres, body_spheres, unit
from .canvas import (
    NEAR,
    Canvas,
    background_for,
    canvas_for,
    to_image,
    validate_camera,
    warp_rectangle,
)
from .room import Room, default_room

__all__ = ["render_people_view", "render_person_view", "render_room", "render_views"]

_MAX_PAIRS = 2_000_000  # sphere-pixel pairs per batch, which bounds the memory for close-ups

_DEFAULT_LIGHT = (0.35, 0.25, 1.0)  # world direction towards the light: above, a little aside


def _draw_spheres(
    canvas: np.ndarray, setup: Canvas, camera: Camera, spheres: Spheres, light: np.ndarray
) -> None:
    """Z-buffer and shade the spheres into the canvas, in place."""
    in_camera = camera.to_camera_frame(spheres.centres)
    depth = in_camera[:, 2]
    keep = np.isfinite(in_camera).all(axis=1) & (depth - spheres.radii > NEAR)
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
    front = FRONT_COLOURS[spheres.parts[index]]
    back = BACK_COLOURS[spheres.parts[index]]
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
    setup: Canvas,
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
    warped = warp_rectangle(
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


def _validate_people(people3d) -> np.ndarray:
    people = np.asarray(people3d, dtype=float)
    if people.ndim != 3 or people.shape[1:] != (len(H36M_JOINTS), 3):
        raise ValueError(
            f"people3d must be (P, 17, 3) H36M joints of one frame in world metres, got shape "
            f"{people.shape}"
        )
    return people


def _people_spheres(people: np.ndarray) -> Spheres:
    """Every person's spheres in one set, so that one z-buffer orders them all."""
    pieces = [body_spheres(joints) for joints in people]
    if not pieces:
        return Spheres.empty()
    names = [field.name for field in fields(Spheres)]
    return Spheres(*(np.concatenate([getattr(piece, name) for piece in pieces]) for name in names))


def render_room(camera: Camera, room: Room | None = None) -> np.ndarray:
    """The empty room as ``camera`` sees it.

    Args:
        camera: a calibrated camera with its image size set.
        room: the room; the default :class:`Room` when None.

    Returns:
        (H, W, 3) uint8 BGR image, H and W the camera's height and width.
    """
    validate_camera(camera)
    room = default_room() if room is None else room
    setup = canvas_for(camera)
    return to_image(background_for(camera, room, setup).copy(), setup)


def render_people_view(
    camera: Camera,
    people3d: np.ndarray,
    room: Room | None = None,
    *,
    shadow: bool = True,
    light_direction=_DEFAULT_LIGHT,
) -> np.ndarray:
    """Figures on the 17 joints of each of P people in one frame, in the room, seen by
    ``camera``; the spheres of all of them share one z-buffer, so people hide each other where
    one is in front of another.

    Args:
        camera: a calibrated camera with its image size set; its distortion is applied to the
            whole image, so each joint lands on ``camera.project(joint)``.
        people3d: (P, 17, 3) H36M joints in world metres (z up), NaN for missing ones (as in
            :func:`render_person_view`); P = 0 gives the empty room.
        room: the room; the default :class:`Room` when None.
        shadow: draw the figures' soft shadows on the floor.
        light_direction: (3,) world direction towards the light, for shading and the shadows.

    Returns:
        (H, W, 3) uint8 BGR image, H and W the camera's height and width.
    """
    validate_camera(camera)
    people = _validate_people(people3d)
    direction = np.asarray(light_direction, dtype=float)
    light = unit(direction) if direction.shape == (3,) else None
    if light is None:
        raise ValueError(
            f"light_direction must be a non-zero (3,) vector, got {direction.tolist()}"
        )
    room = default_room() if room is None else room
    setup = canvas_for(camera)
    canvas = background_for(camera, room, setup).copy()
    spheres = _people_spheres(people)
    if len(spheres.radii):
        if shadow:
            _draw_shadow(canvas, setup, camera, spheres.centres, spheres.radii, room, light)
        _draw_spheres(canvas, setup, camera, spheres, light)
    return to_image(canvas, setup)


def render_person_view(
    camera: Camera,
    joints3d: np.ndarray,
    room: Room | None = None,
    *,
    shadow: bool = True,
    light_direction=_DEFAULT_LIGHT,
) -> np.ndarray:
    """A person-like figure on the 17 joints of one frame, in the room, seen by ``camera``:
    :func:`render_people_view` of one person.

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
    validate_camera(camera)
    joints = _validate_joints(joints3d)
    return render_people_view(
        camera, joints[None], room, shadow=shadow, light_direction=light_direction
    )


def render_views(
    cameras: Sequence[Camera], joints3d: np.ndarray, room: Room | None = None, **options
) -> list[np.ndarray]:
    """One frame seen by every camera.

    Args:
        cameras: C cameras.
        joints3d: (17, 3) H36M joints in world metres.
        room: as for :func:`render_person_view`.
        **options: as for :func:`render_person_view`.

    Returns:
        C (H_c, W_c, 3) uint8 BGR images.
    """
    joints = _validate_joints(joints3d)
    return [render_person_view(camera, joints, room, **options) for camera in cameras]
