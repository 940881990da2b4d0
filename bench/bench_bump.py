"""A bumped camera (issue 23, part 2): how soon the calibration node names it, how well it
re-estimates it alone, and how many labels used its stale pose in between.

(a) Synthetic, truth known: a calibrated 4-camera rig (``make_scene``, 1 px of noise), camera
    2 rolled 8 deg about its optical axis after 60 sets, through the calibration node's
    session (``RigSession.label``, the node's code without DDS), 5 scenes.
(b) Real footage: Pose2Sim's Demo_SinglePerson played twice in one recording, the second time
    with cam02's images turned 8 deg about its principal point and the stamps going on from
    the first pass, through ``epipose pipeline --detector mediapipe --no-learn``. Scored
    against Qualisys's rig with cam02 rolled by the camera roll that turning matches (its sign
    is found by projecting).

    .venv/bin/python bench/bench_bump.py [--skip-real] [--rerun]

Prints what it measured; targets (issue 23): named within 30 frames of the bump, the rig after
it within 1.5 deg median / 3 deg max of the bumped reference, no label with the stale camera.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from pose2sim_demo import CACHE, full_bag, pose2sim_demo  # noqa: E402

from epipose_core.cameras.calibration_files import load_calibration  # noqa: E402
from epipose_core.cameras.camera import Camera  # noqa: E402
from epipose_core.geometry import relative_rotation_errors_deg, rotation_angle_deg  # noqa: E402
from epipose_core.people.one_person import LabelingOptions  # noqa: E402
from epipose_core.people.session import RigSession, SetLabels  # noqa: E402
from epipose_core.people.settings import RigSettings  # noqa: E402
from epipose_core.synthetic import make_scene, observe, rolled  # noqa: E402

ROLL_DEG = 8.0
BUMPED = 2  # cam2 of the synthetic rig, cam02 (index 1) of the demo's is BUMPED_REAL
BUMPED_REAL = "cam02"
BUMP_AT = 60
N_SETS = 200
PERIOD_NS = 33_333_333
EPIPOSE = ROOT / ".venv" / "bin" / "epipose"
WORK = CACHE / "bump"
FIRST_PASS_FRAMES = 90  # of Demo_SinglePerson's 100, as a single pass of it calibrates


# --- (a) synthetic ---------------------------------------------------------------------------


def _through_session(cameras, points2d, confidence, names, **settings) -> list[SetLabels]:
    """Every frame of (C, F, J, 2) detections through a session calibrated with ``cameras``, as
    the node labels them (``label_and_hold``): each set's labels as made (for its bump event)
    and the labels that went out, in set order."""
    session = RigSession.from_settings(RigSettings(cameras=names, **settings), LabelingOptions())
    labeler = session.install(list(cameras), None)
    session.calibrated = labeler.cameras
    found, published = [], []

    def label(synced) -> None:
        made, released = session.label_and_hold(labeler, synced)
        found.append(made)
        published.extend(released)

    for frame in range(points2d.shape[1]):
        for index, name in enumerate(names):
            item = (frame * PERIOD_NS, points2d[index, frame][None],
                    confidence[index, frame][None], np.array([0]), "")  # fmt: skip
            for synced in session.add_pose(name, item)[0]:
                label(synced)
    for synced in session.flush():
        label(synced)
    return found, published + session.release_held()


def synthetic(seed: int, **settings) -> dict[str, float]:
    """One scene: sets to the naming, the re-estimate's errors, stale labels that went out."""
    scene = make_scene(n_cameras=4, n_frames=N_SETS, noise_px=1.0, seed=seed)
    names = [f"cam{index}" for index in range(4)]
    bumped = rolled(scene.cameras[BUMPED], ROLL_DEG)
    points2d, confidence = scene.points2d.copy(), scene.confidence.copy()
    later, weights, _ = observe([bumped], scene.points3d[BUMP_AT:], 1.0, seed=seed + 100)
    points2d[BUMPED, BUMP_AT:], confidence[BUMPED, BUMP_AT:] = later[0], weights[0]
    started = time.perf_counter()
    found, published = _through_session(scene.cameras, points2d, confidence, names, **settings)
    seconds = time.perf_counter() - started
    events = {s.bump.kind: (i, s.bump) for i, s in enumerate(found) if s.bump is not None}
    named_at = events["named"][0] if "named" in events else len(found)
    stale = [(i, p) for i, s in enumerate(published[BUMP_AT:named_at], BUMP_AT)
             for p in s.people if BUMPED in p.detections]  # fmt: skip
    stale_error_mm = [
        1e3 * np.nanmean(np.linalg.norm(p.label.points3d - scene.points3d[i], axis=-1))
        for i, p in stale
    ]
    row = {"named_after": named_at - BUMP_AT, "stale_labels": len(stale),
           "sets_before_naming": named_at - BUMP_AT, "ms_per_set": 1e3 * seconds / len(found),
           "stale_error_mm": float(np.max(stale_error_mm)) if stale else float("nan")}  # fmt: skip
    if "re-estimated" in events:
        installed_at, event = events["re-estimated"]
        new = event.resection.camera
        row["installed_after"] = installed_at - BUMP_AT
        row["rotation_error_deg"] = rotation_angle_deg(new.R @ bumped.R.T)
        row["centre_error_mm"] = 1e3 * np.linalg.norm(new.center - bumped.center)
        row["inliers"] = event.resection.n_inliers / event.resection.n_points
    return row


def report_synthetic() -> None:
    print(f"(a) synthetic: 4 cameras, 1 px noise, cam{BUMPED} rolled {ROLL_DEG:g} deg after "
          f"{BUMP_AT} sets, {N_SETS} sets, through RigSession.label_and_hold "
          "(the node's labelling)")  # fmt: skip
    for seed in range(5):
        row, unheld = synthetic(seed), synthetic(seed, label_hold_sets=0)
        kept = synthetic(seed, label_hold_sets=0, drop_departed_views=False)
        print(
            f"  scene {seed}: named {row['named_after']} sets after the bump, re-estimated "
            f"{row.get('installed_after', float('nan')):.0f} sets after it, "
            f"{row.get('rotation_error_deg', float('nan')):.3f} deg and "
            f"{row.get('centre_error_mm', float('nan')):.1f} mm from the rolled truth "
            f"({row.get('inliers', float('nan')):.0%} inliers); labels out with the stale "
            f"cam{BUMPED} before it was named: {row['stale_labels']} of "
            f"{row['sets_before_naming']} sets; without the hold {unheld['stale_labels']} "
            f"(worst {unheld['stale_error_mm']:.0f} mm from the truth), without the hold and "
            f"the per-set check {kept['stale_labels']}; {row['ms_per_set']:.1f} ms a set"
        )
    clean = make_scene(n_cameras=4, n_frames=N_SETS, noise_px=1.0, seed=11)
    found, _ = _through_session(clean.cameras, clean.points2d, clean.confidence,
                                [f"cam{index}" for index in range(4)])  # fmt: skip
    named = sum(s.bump is not None for s in found)
    left_out = sum(len(s.stamps) < 4 for s in found)
    print(f"  un-bumped scene: {named} cameras named, {left_out} of {len(found)} sets with a view "
          "left out")  # fmt: skip


# --- (b) real footage ------------------------------------------------------------------------


def roll_sign(camera: Camera, turn: np.ndarray) -> tuple[float, dict[float, float]]:
    """The camera roll (+-ROLL_DEG) whose projections match turning ``camera``'s image by the
    (2, 3) affine ``turn``, and each sign's median pixel error, from points in front of it."""
    rng = np.random.default_rng(0)
    in_camera = np.column_stack([rng.uniform(-1, 1, (500, 2)), np.full(500, 4.0)])
    world = (in_camera - camera.t) @ camera.R  # R^T (x - t)
    pixels = camera.project(world)
    turned = pixels @ turn[:, :2].T + turn[:, 2]
    errors = {
        sign * ROLL_DEG: float(np.median(np.linalg.norm(
            rolled(camera, sign * ROLL_DEG).project(world) - turned, axis=1)))
        for sign in (1.0, -1.0)
    }  # fmt: skip
    return min(errors, key=lambda k: errors[k]), errors


def write_bumped_bag(source: Path, target: Path, calibration: dict[str, Camera]) -> float:
    """``source`` twice in one bag, the second pass after the first with cam02's images turned
    +ROLL_DEG (OpenCV's sense) about its principal point; returns the matching camera roll."""
    from epipose_ros.bag import BagReader, BagWriter
    from epipose_ros.conversions import ns_to_stamp

    reader = BagReader(source)
    topics = {topic.name: topic for topic in reader.topics()}
    messages = list(reader.messages())
    stamps = sorted({m.log_time_ns for m in messages if m.topic.endswith("/camera_info")})
    shift = stamps[-1] - stamps[0] + (stamps[1] - stamps[0])  # the next frame after the last
    info = next(m.message for m in messages if m.topic == f"/{BUMPED_REAL}/camera_info")
    centre = (info.k[2], info.k[5])
    turn = cv2.getRotationMatrix2D(centre, ROLL_DEG, 1.0)
    sign, _ = roll_sign(calibration[BUMPED_REAL], turn)
    with BagWriter(target) as writer:
        for topic in topics.values():
            writer.add_topic(topic.name, topic.type_name, qos=topic.qos_profiles)
        for item in messages:
            writer.write(item.topic, item.message, item.log_time_ns)
        for item in messages:
            message = item.message
            if not hasattr(message, "header") or item.topic.startswith("/epipose/"):
                continue  # the reference rig is latched once
            message.header.stamp = ns_to_stamp(item.log_time_ns + shift)
            if item.topic == f"/{BUMPED_REAL}/image_raw/compressed":
                image = cv2.imdecode(
                    np.frombuffer(bytes(message.data), np.uint8), cv2.IMREAD_COLOR
                )
                turned = cv2.warpAffine(image, turn, (image.shape[1], image.shape[0]))
                message.data = cv2.imencode(".jpg", turned, [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
                message.data = message.data.tobytes()
            writer.write(item.topic, message, item.log_time_ns + shift)
    return sign


def _gaps(labelled: list[int], frames: list[int]) -> tuple[int, int]:
    """[start, stop) indices into ``frames`` of the longest run without a label."""
    have, best, start = set(labelled), (0, 0), None
    for index in range(len(frames) + 1):
        if index < len(frames) and frames[index] not in have:
            start = index if start is None else start
        elif start is not None:
            best, start = max(best, (start, index), key=lambda r: r[1] - r[0]), None
    return best


def score_real(out: Path, calibration: list[Camera], sign: float, pass_start_ns: int) -> None:
    from epipose_ros.bag import BagReader
    from epipose_ros.commands.recorded_run import read_recorded_run
    from epipose_ros.conversions import pose_array_to_extrinsics

    run = read_recorded_run(out)
    reader = BagReader(out)
    extrinsics = [pose_array_to_extrinsics(m.message)
                  for m in reader.messages(topics=["/epipose/extrinsics"])]  # fmt: skip
    by_name = {camera.name: camera for camera in calibration}
    order = run.cameras
    bumped = [rolled(c, sign) if c.name == BUMPED_REAL else c for c in
              (by_name[name] for name in order)]  # fmt: skip
    unbumped = [by_name[name] for name in order]

    def errors(rig, reference) -> str:
        found = relative_rotation_errors_deg(
            np.stack([R for R, _ in rig]), np.stack([c.R for c in reference])
        )
        values = np.array(list(found.values()))
        return f"median {np.median(values):.2f}, max {values.max():.2f} deg"

    print(f"  {len(extrinsics)} epipose/extrinsics messages; order {order}")
    print(f"  first rig vs Qualisys: {errors(extrinsics[0], unbumped)}")
    print(f"  last rig vs Qualisys with {BUMPED_REAL} rolled {sign:+g} deg: "
          f"{errors(extrinsics[-1], bumped)} (vs Qualisys unrolled: "
          f"{errors(extrinsics[-1], unbumped)})")  # fmt: skip
    frames = sorted(run.labels[order[0]])
    second = [stamp for stamp in frames if stamp >= pass_start_ns]
    cam02 = sorted(run.labels[BUMPED_REAL])
    start, stop = _gaps(cam02, second)
    stale = [stamp for stamp in cam02 if pass_start_ns <= stamp < second[start]] if second else []
    print(
        f"  second pass: {len(second)} sets labelled in {order[0]}; {BUMPED_REAL}'s labels stop "
        f"{start} frames into it and come back {stop} frames in ({stop - start} left out); "
        f"labels with the stale {BUMPED_REAL} after the bump: {len(stale)}; "
        f"{BUMPED_REAL} labels in the first pass {len([s for s in cam02 if s < pass_start_ns])}"
    )


def report_real(rerun: bool) -> None:
    demo = pose2sim_demo()
    if demo is None:
        print("(b) real footage: skipped, Pose2Sim's demo is not available (no PyPI)")
        return
    if importlib.util.find_spec("mediapipe") is None:
        print("(b) real footage: skipped, mediapipe is not installed")
        return
    WORK.mkdir(parents=True, exist_ok=True)
    reference = load_calibration(demo / "calibration" / "Calib.qca.txt")
    source, bag, out = full_bag(demo, "SinglePerson"), WORK / "bumped.mcap", WORK / "out.mcap"
    sign = write_bumped_bag(source, bag, {camera.name: camera for camera in reference})
    from epipose_ros.bag import BagReader

    reader = BagReader(source)
    stamps = sorted({m.log_time_ns for m in reader.messages(topics=["/cam01/camera_info"])})
    pass_start = stamps[-1] + (stamps[1] - stamps[0])
    info = next(m.message for m in reader.messages(topics=[f"/{BUMPED_REAL}/camera_info"]))
    turn = cv2.getRotationMatrix2D((info.k[2], info.k[5]), ROLL_DEG, 1.0)
    _, sign_errors = roll_sign(next(c for c in reference if c.name == BUMPED_REAL), turn)
    print(f"(b) real footage: Demo_SinglePerson twice, {BUMPED_REAL}'s images turned "
          f"{ROLL_DEG:g} deg (cv2) the second time: matches a camera roll of {sign:+g} deg "
          f"(median projection error {sign_errors[sign]:.2f} px, {sign_errors[-sign]:.1f} px "
          "the other way)")  # fmt: skip
    if rerun or not out.exists():
        started = time.perf_counter()
        # The pipeline fits min_frames to 90 % of the bag (180 here), which would calibrate
        # from both passes, the bumped one included: the rig calibrates from the first.
        params = WORK / "first_pass.yaml"
        params.write_text(
            f"calibration:\n  ros__parameters:\n    min_frames: {FIRST_PASS_FRAMES}\n"
        )
        command = [str(EPIPOSE), "pipeline", str(bag), "--out", str(out),
                   "--detector", "mediapipe", "--no-learn", "--params", str(params)]  # fmt: skip
        run = subprocess.run(command, capture_output=True, text=True)
        (WORK / "pipeline.log").write_text(run.stdout + run.stderr)
        if run.returncode != 0:
            print(f"  the pipeline failed ({run.returncode}); see {WORK / 'pipeline.log'}")
            return
        print(f"  pipeline: {time.perf_counter() - started:.0f} s")
    for line in (WORK / "pipeline.log").read_text().splitlines():
        if BUMPED_REAL in line and ("departs" in line or "re-estimat" in line):
            print("  log:", line.split("]: ", 1)[-1])
    score_real(out, reference, sign, pass_start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--skip-real", action="store_true", help="the synthetic half only")
    parser.add_argument("--skip-synthetic", action="store_true", help="the real half only")
    parser.add_argument("--rerun", action="store_true", help="run the pipeline again")
    arguments = parser.parse_args()
    if not arguments.skip_synthetic:
        report_synthetic()
    if not arguments.skip_real:
        report_real(arguments.rerun)


if __name__ == "__main__":
    main()
