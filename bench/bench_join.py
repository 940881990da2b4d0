"""A camera that joins the calibrated rig at run time (issue 23, part 3).

(a) Synthetic, truth known: a 4-camera ``make_scene`` rig (1 px of noise) whose first three
    cameras are installed with their true poses; after 20 sets ``set_cameras`` adds the fourth,
    through the calibration node's session (``RigSession``, the node's code without DDS), 5
    scenes. Scored: the placed camera's rotation and centre against the truth.
(b) Real footage: Pose2Sim's Demo_SinglePerson, BlazePose's detections of it (``epipose
    pipeline --detector mediapipe --no-learn``, run once and cached), played three times to
    the calibration node over DDS:
    - first pass, cam01-cam03 only: the node self-calibrates the three from 90 frames;
    - second pass (stamps going on): ``cameras`` is set to all four through the node's
      parameter service, as ``ros2 param set /calibration cameras "[...]"`` does. cam04 is
      placed against the three from the labels (resection), published, and labels from then
      on;
    - once cam04 has seen the person in min_frames (90) frames, the node calibrates the four
      together from their tracks (``refine_after_join``; ``epipose/recalibrate`` if not);
    - third pass: cam02 is removed (it still publishes): its labels stop, the others' go on.
    Scored against Qualisys's calibration (independent of the detections): every camera
    pair's relative rotation in the three-camera rig and in the four after the join, and the
    pairs with cam04 alone; beside it, the same footage calibrated with all four cameras from
    the start (the pipeline run's own figure).

    .venv/bin/python bench/bench_join.py [--skip-real] [--rerun]

Prints what it measured.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from pose2sim_demo import CACHE, DEMO_NAMES, full_bag, pose2sim_demo  # noqa: E402

from epipose_core import strict_json  # noqa: E402
from epipose_core.cameras.calibration_files import load_calibration  # noqa: E402
from epipose_core.geometry import relative_rotation_errors_deg, rotation_angle_deg  # noqa: E402
from epipose_core.people.one_person import LabelingOptions  # noqa: E402
from epipose_core.people.session import RigSession  # noqa: E402
from epipose_core.people.settings import RigSettings  # noqa: E402
from epipose_core.synthetic import make_scene  # noqa: E402

EPIPOSE = Path(sys.executable).parent / "epipose"
WORK = CACHE / "join"
JOINING, LEAVING = "cam04", "cam02"


def synthetic(seed: int) -> tuple[float, float, int]:
    """One scene: the placed camera's rotation error (deg), centre error (mm), and the set
    it was placed at (counted from the join)."""
    scene = make_scene(n_cameras=4, n_frames=120, noise_px=1.0, seed=seed)
    names = [f"cam{index}" for index in range(4)]
    session = RigSession.from_settings(RigSettings(cameras=names[:3]), LabelingOptions())
    labeler = session.install(list(scene.cameras[:3]), None)
    session.calibrated = labeler.cameras
    truth = scene.cameras[3]
    placed_at = -1
    for frame in range(120):
        if frame == 20:
            session.set_cameras(names)
            session.set_intrinsics("cam3", truth.with_pose(np.eye(3), np.zeros(3)))
        for index, name in enumerate(session.active_cameras):
            item = (frame * 33_333_333, scene.points2d[index, frame][None],
                    scene.confidence[index, frame][None], np.array([0]), "")  # fmt: skip
            for synced in session.add_pose(name, item)[0]:
                found = session.label(labeler, synced)
                if found.joined is not None and found.joined.kind == "joined":
                    placed_at = frame - 20
    if len(labeler.cameras) < 4:
        return float("nan"), float("nan"), placed_at
    placed = labeler.cameras[3]
    return (float(rotation_angle_deg(placed.R @ truth.R.T)),
            1e3 * float(np.linalg.norm(placed.center - truth.center)), placed_at)  # fmt: skip


def report_synthetic() -> None:
    rows = [synthetic(seed) for seed in range(5)]
    rotation, centre, at = (np.array(column) for column in zip(*rows, strict=True))
    print(
        f"synthetic, 3 known cameras + 1 joining, 5 scenes: placed {at.min()}-{at.max()} sets "
        f"after the join; rotation {rotation.min():.3f}-{rotation.max():.3f} deg, centre "
        f"{centre.min():.1f}-{centre.max():.1f} mm from the truth"
    )


def detections(rerun: bool) -> Path | None:
    """The pipeline's recording of Demo_SinglePerson (pose2d and camera_info per camera)."""
    demo = pose2sim_demo()
    if demo is None:
        print("skipped: the pose2sim wheel could not be fetched from PyPI")
        return None
    out = WORK / "detections.mcap"
    if out.exists() and not rerun:
        return out
    WORK.mkdir(parents=True, exist_ok=True)
    command = [str(EPIPOSE), "pipeline", str(full_bag(demo, "SinglePerson")), "--out", str(out),
               "--detector", "mediapipe", "--no-learn", "--reference-calibration",
               str(demo / "calibration" / "Calib.qca.txt")]  # fmt: skip
    print("detecting:", " ".join(command), flush=True)
    subprocess.run(command, check=True, capture_output=True)
    return out


def frames(recording: Path) -> tuple[list[int], dict[str, dict[int, tuple]]]:
    """The recording's pose2d stamps (cam01's, sorted) and per camera stamp -> (pose2d,
    camera_info) messages."""
    from epipose_ros.bag import BagReader
    from epipose_ros.conversions import stamp_to_ns

    reader = BagReader(recording)
    by_camera: dict[str, dict[int, list]] = {name: {} for name in DEMO_NAMES}
    topics = [f"/{n}/{kind}" for n in DEMO_NAMES for kind in ("pose2d", "camera_info")]
    for item in reader.messages(topics=topics):
        _, camera, kind = item.topic.split("/")
        stamp = stamp_to_ns(item.message.header.stamp)
        slot = by_camera[camera].setdefault(stamp, [None, None])
        slot[0 if kind == "pose2d" else 1] = item.message
    paired = {
        c: {s: tuple(m) for s, m in v.items() if None not in m} for c, v in by_camera.items()
    }
    return sorted(paired[DEMO_NAMES[0]]), paired


def run_passes(recording: Path, params: dict, uncalibrated: tuple[str, ...] = ()) -> dict:
    """Three passes through a calibration node, the cameras ``uncalibrated`` sending a
    camera_info K of zeros; what came out."""
    from geometry_msgs.msg import PoseArray
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import CameraInfo, PointCloud2

    from epipose_ros import conversions
    from epipose_ros.commands.node_session import Monitor, NodeSession, wait_until
    from epipose_ros.conversions import ns_to_stamp, stamp_to_ns
    from epipose_ros.dds import open_context
    from epipose_ros.nodes.calibration import CalibrationNode
    from epipose_ros.topic_qos import LATCHED_QOS, RESULT_QOS, SENSOR_QOS

    stamps, messages = frames(recording)
    period = int(np.median(np.diff(stamps)))
    span = stamps[-1] - stamps[0] + period
    context, _ = open_context([])
    session = NodeSession(context)
    first = [n for n in DEMO_NAMES if n != JOINING]
    overrides = [Parameter(k, value=v) for k, v in {**params, "cameras": first}.items()]
    node = session.add(CalibrationNode(context=context, parameter_overrides=overrides))
    monitor = session.add(Monitor(list(DEMO_NAMES), None, context=context))
    player = session.add(Node("bench_join_player", context=context))
    poses = {
        n: player.create_publisher(PointCloud2, f"{n}/pose2d", RESULT_QOS) for n in DEMO_NAMES
    }
    infos = {n: player.create_publisher(CameraInfo, f"{n}/camera_info", SENSOR_QOS)
             for n in DEMO_NAMES}  # fmt: skip
    labels: dict[str, list[int]] = {n: [] for n in DEMO_NAMES}
    extrinsics: list[PoseArray] = []  # every rig the node published, in order
    player.create_subscription(PoseArray, "epipose/extrinsics", extrinsics.append, LATCHED_QOS)
    focal: list[float] = []  # the joining camera's focal length as the rig published it

    def on_focal(message: CameraInfo) -> None:
        focal.append(float(message.k[0]))

    player.create_subscription(CameraInfo, f"epipose/{JOINING}/camera_info", on_focal, LATCHED_QOS)

    def on_label(camera: str, message: PointCloud2) -> None:
        labels[camera].append(stamp_to_ns(message.header.stamp))

    for name in DEMO_NAMES:
        player.create_subscription(
            PointCloud2, f"{name}/pose3d_label", partial(on_label, name), RESULT_QOS
        )
    wait_until(lambda: all(poses[n].get_subscription_count() for n in first), 10)

    sent = [0]

    def play(pass_index: int, cameras: list[str]) -> None:
        """One pass of ``cameras``' messages, then wait until the node has read them all."""
        for stamp in stamps:
            shifted = stamp + pass_index * span
            for name in cameras:
                found = messages[name].get(stamp)
                if found is None:
                    continue
                pose, info = found
                pose.header.stamp = info.header.stamp = ns_to_stamp(shifted)
                if name in uncalibrated:
                    info.k, info.p = [0.0] * 9, [0.0] * 12
                infos[name].publish(info)
                poses[name].publish(pose)
                sent[0] += name in node.session.active_cameras
            time.sleep(0.03)
        wait_until(lambda: node.counts["poses"] + node.counts["bad_messages"] >= sent[0], 60)

    started = time.perf_counter()
    play(0, first)
    wait_until(lambda: node.calibrated_cameras is not None and not node.busy, 300)
    monitor.set_parameter("calibration", "cameras", list(DEMO_NAMES))
    play(1, list(DEMO_NAMES))
    # refine_after_join: once cam04 has seen the person in min_frames frames, the four are
    # calibrated together; epipose/recalibrate if it saw fewer
    refined_by = "refine_after_join"
    if not wait_until(lambda: node.counts["calibrations"] > 1 or node.session.calibrating, 10):
        refined_by = "epipose/recalibrate"
        monitor.call("epipose/recalibrate")
    wait_until(lambda: node.counts["calibrations"] > 1 and not node.busy, 300)
    refined_at = len(extrinsics)  # what came after: a bump watch's re-estimates in pass 3
    remaining = [n for n in DEMO_NAMES if n != LEAVING]
    monitor.set_parameter("calibration", "cameras", remaining)
    play(2, list(DEMO_NAMES))  # cam02 still publishes: nobody listens
    monitor.call("epipose/flush")
    wait_until(lambda: not node.busy, 30)
    time.sleep(1.0)
    seconds = time.perf_counter() - started
    rigs = [conversions.pose_array_to_extrinsics(m) for m in extrinsics]
    placed = [rig for rig in rigs[:refined_at] if len(rig) == 4]
    later = [rig for rig in rigs[refined_at:] if len(rig) == 4]
    result = {"three": rigs[0], "four": placed[0] if placed else [],
              "recalibrated": placed[-1] if len(placed) > 1 else [], "refined_by": refined_by,
              "after_pass_3": later[-1] if later else [],
              "labels": labels, "focal": focal,
              "span": span, "t0": stamps[0], "n_frames": len(stamps),
              "seconds": seconds}  # fmt: skip
    session.close()
    return result


def pair_errors(rig: list[tuple], reference) -> dict[tuple[str, str], float]:
    """Every camera pair's relative rotation error (deg) of a published rig, (R, t) per camera
    in the node's order (the demo's: cam04 joined last), against ``reference``."""
    names = [name for name in DEMO_NAMES if len(rig) == 4 or name != JOINING]
    by_name = {camera.name: camera for camera in reference}
    found = relative_rotation_errors_deg(
        np.stack([R for R, _ in rig]), np.stack([by_name[n].R for n in names])
    )
    return {(names[i], names[j]): value for (i, j), value in found.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rerun", action="store_true", help="detect again, not from the cache")
    parser.add_argument("--skip-real", action="store_true", help="the synthetic section only")
    args = parser.parse_args()
    report_synthetic()
    if args.skip_real:
        return
    recording = detections(args.rerun)
    if recording is None:
        return
    demo = pose2sim_demo()
    assert demo is not None
    reference = load_calibration(demo / "calibration" / "Calib.qca.txt")
    summary = strict_json.loads(recording.with_suffix(".summary.json").read_text())
    together = summary["evaluation"]["extrinsics"]
    params = {"min_frames": 90, "publish_markers": False}
    report_real(run_passes(recording, params), reference, together, "its recorded K")
    joining_focal = {c.name: c.focal_length for c in reference}[JOINING]
    found = run_passes(recording, params, uncalibrated=(JOINING,))
    report_real(found, reference, together, f"a K of zeros (Qualisys: {joining_focal:.0f} px)")
    if found["focal"]:
        placed, refined = found["focal"][0], found["focal"][-1]
        print(f"  {JOINING}'s focal length: {placed:.0f} px placed "
              f"({100 * (placed / joining_focal - 1):+.1f} %), {refined:.0f} px calibrated "
              f"with the others ({100 * (refined / joining_focal - 1):+.1f} %)")  # fmt: skip


def report_real(found: dict, reference, together: dict, joining_k: str) -> None:
    """What one :func:`run_passes` measured, against Qualisys."""
    print(f"Demo_SinglePerson, BlazePose, three passes of {found['n_frames']} frames through the "
          f"calibration node over DDS, {JOINING} joining with {joining_k} "
          f"({found['seconds']:.0f} s):")  # fmt: skip
    three = pair_errors(found["three"], reference)
    print(
        f"  pass 1, {[n for n in DEMO_NAMES if n != JOINING]} self-calibrated: pairs vs Qualisys "
        f"median {np.median(list(three.values())):.2f}, max {max(three.values()):.2f} deg"
    )
    four = found["four"]
    if len(four) < 4:
        print(f"  pass 2: {JOINING} was NOT placed")
        return
    errors = pair_errors(four, reference)
    with_new = [v for pair, v in errors.items() if JOINING in pair]
    print(
        f"  pass 2, {JOINING} joined through the 'cameras' parameter and placed: all pairs "
        f"median {np.median(list(errors.values())):.2f}, max {max(errors.values()):.2f} deg; "
        f"the pairs with {JOINING} median {np.median(with_new):.2f}, max {max(with_new):.2f}"
    )
    again = pair_errors(found["recalibrated"], reference) if found["recalibrated"] else {}
    if not again:
        print("  the four were NOT calibrated together after the join")
        return
    print(f"  then the four calibrated together ({found['refined_by']}): all pairs median "
          f"{np.median(list(again.values())):.2f}, max {max(again.values()):.2f} deg")  # fmt: skip
    print(
        f"  (the four calibrated together from the start, the pipeline's own figure: "
        f"median {together['median_deg']:.2f}, max {together['max_deg']:.2f} deg)"
    )
    span, t0, n = found["span"], found["t0"], found["n_frames"]

    def in_pass(name: str, index: int) -> list[int]:
        start = t0 + index * span
        return sorted({s for s in found["labels"][name] if start <= s < start + span})

    joined = in_pass(JOINING, 1)
    first_label = (joined[0] - t0 - span) * n // span if joined else None
    print(
        f"  pass 2: {JOINING} labelled {len(joined)} of {n} frames, its first label "
        f"{first_label} frames into the pass; {DEMO_NAMES[0]} labelled "
        f"{len(in_pass(DEMO_NAMES[0], 1))}"
    )
    print(
        f"  pass 3, {LEAVING} removed: {LEAVING} labelled {len(in_pass(LEAVING, 2))} frames, "
        + ", ".join(f"{c} {len(in_pass(c, 2))}" for c in DEMO_NAMES if c != LEAVING)
    )

    if found["after_pass_3"]:  # the bump watch re-estimated a camera with three left
        final = pair_errors(found["after_pass_3"], reference)
        median, worst = np.median(list(final.values())), max(final.values())
        print(f"  pass 3 ended with a camera re-estimated by the bump watch: all pairs median "
              f"{median:.2f}, max {worst:.2f} deg")  # fmt: skip

    def within(pairs: dict) -> str:  # a bumped camera's target (issue 23), for comparison
        held = np.median(list(pairs.values())) <= 1.5 and max(pairs.values()) <= 3.0
        return "within" if held else "NOT within"

    print(f"  against 1.5 / 3 deg: the rig with {JOINING} placed {within(errors)}, calibrated "
          f"together {within(again)}")  # fmt: skip


if __name__ == "__main__":
    main()
