"""Where the calibration node put the floor, against a reference rig's (issue 22, part 3).

Reads the recording of a run through the nodes (``epipose pipeline``'s OUT, or ``epipose bag
record`` of a live rig): its last /tf_static (``epipose_rig`` -> each camera's optical frame,
z up on the floor once the node has found it) and camera 0's labels. The reference calibration
(Qualisys's, whose world is z up with the floor at z = 0) is brought onto the rig by the
similarity that maps the rig's camera centres onto the reference's, so that neither the rig's
scale nor its heading enters. Then, in the reference's world:

- up: the angle between the rig's z axis and the reference's;
- floor: the height of the rig's z = 0 plane under each labelled person's ankles (0 is right);
- ankles: the labelled ankles' height above the reference floor, and the height of the same
  detections' ankles triangulated through the reference calibration alone (eval's consistent
  reference);
- the people's own up: the rig's estimator (``estimate_floor``) on those detections
  triangulated through the reference (eval's robust reference), against the reference's z: how
  far from vertical the people put up when the calibration is exact, what no calibration fixes.

With BlazePose the rig takes the floor's height from the heels and toes
(``epipose_core.geometry.floor``); with a detector without feet it puts it an ankle's height and a
shoe, about 10 cm, below the standing ankles, so where the detector's ankles stand higher above
the reference's floor than that, the floor follows them.

    .venv/bin/python bench/bench_floor.py OUT.mcap Calib.qca.txt [OUT2.mcap Calib2.qca.txt ...]

Prints what it measured; target (issue 22): the people stand along +z on z = 0 within 5 cm.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from epipose_core.cameras.calibration_files import load_calibration  # noqa: E402
from epipose_core.geometry.floor import estimate_floor  # noqa: E402
from epipose_core.geometry.rotations import similarity_transform  # noqa: E402
from epipose_core.skeleton import H36M_JOINTS  # noqa: E402
from epipose_ros.bag import BagReader  # noqa: E402
from epipose_ros.commands.recorded_run import read_recorded_run, reference_truths  # noqa: E402
from epipose_ros.conversions.poses import cloud_to_pose3d  # noqa: E402
from epipose_ros.conversions.tf import tf_to_extrinsics  # noqa: E402

ANKLES = [H36M_JOINTS.index("right_foot"), H36M_JOINTS.index("left_foot")]
TARGET_CM = 5.0


def _centre(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(3,) a camera's centre from its world-to-camera (R (3, 3), t (3,))."""
    return -rotation.T @ translation


def measure(recording: Path, reference_file: Path) -> dict[str, float]:
    """Up (deg), the floor under the ankles and the ankles above the reference floor (cm)."""
    reader = BagReader(recording)
    tf_static = [m.message for m in reader.messages(topics=["/tf_static"])]
    rig = tf_to_extrinsics(tf_static[-1])
    reference = load_calibration(reference_file)
    frames = [next(f for f in rig if f.startswith(camera.name)) for camera in reference]
    rig_centres = np.stack([_centre(*rig[frame]) for frame in frames])
    reference_centres = np.stack([_centre(camera.R, camera.t) for camera in reference])
    scale, rotation, translation = similarity_transform(rig_centres, reference_centres)
    up = rotation[:, 2]  # the rig's z axis in the reference's world
    labels = [m.message for m in reader.messages(topics=[f"/{reference[0].name}/pose3d_label"])]
    cam0_rotation, cam0_translation = rig[frames[0]]
    ankles = []
    for message in labels:
        points, _ = cloud_to_pose3d(message)  # (P, J, 3) in camera 0's optical frame
        in_rig = (points[:, ANKLES] - cam0_translation) @ cam0_rotation  # R^T (x - t)
        ankles.append((scale * in_rig @ rotation.T + translation).reshape(-1, 3))
    world_ankles = np.concatenate(ankles)
    world_ankles = world_ankles[np.isfinite(world_ankles).all(axis=1)]
    # the rig's floor: the plane through `translation` with normal `up`; its height under x, y
    below = world_ankles.copy()
    below[:, 2] = (
        translation[2]
        - (
            up[0] * (world_ankles[:, 0] - translation[0])
            + up[1] * (world_ankles[:, 1] - translation[1])
        )
        / up[2]
    )
    robust, consistent = reference_truths(
        read_recorded_run(recording, with_detections=True), reference_file
    )
    people_up = estimate_floor(np.concatenate(list(robust.ground_truth.values()))).rotation[2]
    triangulated = np.concatenate(
        [p[:, ANKLES].reshape(-1, 3) for p in consistent.ground_truth.values()]
    )
    triangulated = triangulated[np.isfinite(triangulated).all(axis=1)]
    return {
        "reference_ankles_cm": float(np.median(triangulated[:, 2]) * 100),
        "up_deg": float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0)))),
        "people_up_deg": float(np.degrees(np.arccos(np.clip(people_up[2], -1.0, 1.0)))),
        "floor_cm": float(np.median(below[:, 2]) * 100),
        "within_target": float(np.mean(np.abs(below[:, 2]) <= TARGET_CM / 100)),
        "floor_spread_cm": float(
            np.percentile(below[:, 2], 95) * 100 - np.percentile(below[:, 2], 5) * 100
        ),
        "ankles_cm": float(np.median(world_ankles[:, 2]) * 100),
        "ankle_rows": float(len(world_ankles)),
        "tf_static": float(len(tf_static)),
    }


def main() -> None:
    arguments = sys.argv[1:]
    if not arguments or len(arguments) % 2:
        raise SystemExit(__doc__)
    worst = 0.0
    for recording, reference in zip(arguments[::2], arguments[1::2], strict=True):
        figures = measure(Path(recording), Path(reference))
        worst = max(worst, abs(figures["floor_cm"]))
        print(
            f"{Path(recording).name}: up {figures['up_deg']:.1f} deg from the reference's; the "
            f"rig's floor {figures['floor_cm']:+.1f} cm under the ankles (5-95 % spread "
            f"{figures['floor_spread_cm']:.1f} cm; within {TARGET_CM:g} cm under "
            f"{figures['within_target']:.0%} of them), the ankles {figures['ankles_cm']:.1f} cm "
            f"above the reference floor ({figures['ankle_rows']:.0f} ankles, "
            f"{figures['tf_static']:.0f} /tf_static messages); the detections triangulated "
            f"through the reference alone put the ankles {figures['reference_ankles_cm']:.1f} cm "
            "above its floor; the people's own up, through the reference, "
            f"{figures['people_up_deg']:.1f} deg from its vertical"
        )
    verdict = "within" if worst <= TARGET_CM else "NOT within"
    print(f"worst floor {worst:.1f} cm: {verdict} {TARGET_CM:g} cm")


if __name__ == "__main__":
    main()
