"""The multi-person BlazePose detector on Pose2Sim's real footage, on one core.

    .venv/bin/python bench/bench_detector.py [--frames 100] [--draw bench_out/detector]

For every camera of Demo_MultiPerson (2 people) and Demo_SinglePerson (1 person), at full
resolution (1088 x 1920): the frames in which the detector finds 1, 2, ... people, the track
ids it gave, and its milliseconds per frame, tracked (the landmark model alone, one pass per
person) and untracked (the person detector on the frame and its tiles, then two landmark
passes per new person), beside the Tasks PoseLandmarker's people count on the same frames.
The process is pinned to one core and each model runs one thread. ``--draw`` writes a few
frames per camera with the keypoints and ids drawn on them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from pose2sim_demo import CACHE, DEMO_NAMES, pose2sim_demo  # noqa: E402

from epipose_core.detectors.backends import MediapipeDetector  # noqa: E402
from epipose_core.detectors.blazepose import BlazePoseSettings, MultiPersonBlazePose  # noqa: E402

_FRAME_NS = 1_000_000_000 // 60
_COLOURS = ((0, 200, 0), (0, 140, 255), (255, 80, 0), (200, 0, 200))


def _frames(video: Path, count: int):
    capture = cv2.VideoCapture(str(video))
    for _ in range(count):
        ok, frame = capture.read()
        if not ok:
            break
        yield frame
    capture.release()


def _draw(frame: np.ndarray, found, path: Path) -> None:
    shown = frame.copy()
    for points, confidence, person in zip(found.points, found.confidence, found.ids, strict=True):
        colour = _COLOURS[int(person) % len(_COLOURS)]
        for (x, y), value in zip(points[:17], confidence[:17], strict=True):
            if np.isfinite(x) and value > 0.3:
                cv2.circle(shown, (int(x), int(y)), 9, colour, -1)
        top = np.nanmin(points[:17, 1])
        cv2.putText(shown, f"id {person}", (int(np.nanmean(points[:17, 0])) - 40, int(top) - 20),
                    cv2.FONT_HERSHEY_SIMPLEX, 2.0, colour, 5)  # fmt: skip
    cv2.imwrite(str(path), cv2.resize(shown, None, fx=0.4, fy=0.4))


def camera_run(
    video: Path, frames: int, draw: Path | None, tasks: bool
) -> tuple[dict, np.ndarray, np.ndarray]:
    """One camera's figures (see the module's text), and its first person's (F, 17, 2) H36M
    joints and (F, 17) confidences (NaN and 0 where nobody was found)."""
    detector = MultiPersonBlazePose(BlazePoseSettings(threads=1))
    legacy = MediapipeDetector(max_people=4) if tasks else None
    people, legacy_people, tracked_ms, untracked_ms, ids = [], [], [], [], set()
    first_points = np.full((frames, 17, 2), np.nan)
    first_confidence = np.zeros((frames, 17))
    for index, frame in enumerate(_frames(video, frames)):
        found = detector.detect(frame, index * _FRAME_NS)
        if len(found.ids):
            first_points[index], first_confidence[index] = (
                found.points[0, :17],
                found.confidence[0, :17],
            )
        cost = detector.last_cost
        (untracked_ms if cost.detected else tracked_ms).append(1e3 * cost.seconds)
        people.append(len(found.ids))
        ids.update(found.ids.tolist())
        if not (np.isfinite(found.points) | ~(found.confidence[..., None] > 0)).all():
            raise RuntimeError(f"{video.name} frame {index}: a seen keypoint is not finite")
        if legacy is not None:
            legacy_people.append(len(legacy.detect(frame, index * _FRAME_NS).ids))
        if draw is not None and index in (0, frames // 3, 2 * frames // 3, frames - 1):
            draw.mkdir(parents=True, exist_ok=True)
            _draw(frame, found, draw / f"{video.parent.parent.name}_{video.stem}_{index:03d}.png")
    detector.close()
    if legacy is not None:
        legacy.close()
    result = {
        "frames": len(people),
        "frames_with_n_people": np.bincount(people, minlength=3).tolist(),
        "track_ids": sorted(ids),
        "tracked_ms_median": float(np.median(tracked_ms)) if tracked_ms else None,
        "tracked_ms_p90": float(np.percentile(tracked_ms, 90)) if tracked_ms else None,
        "untracked_ms_median": float(np.median(untracked_ms)) if untracked_ms else None,
        "untracked_frames": len(untracked_ms),
        "counts": vars(detector.counts),
    }
    if legacy is not None:
        result["tasks_frames_with_n_people"] = np.bincount(legacy_people, minlength=3).tolist()
    return result, first_points, first_confidence


def left_right_through_qualisys(
    points: np.ndarray, confidence: np.ndarray, qualisys: Path, calibration: Path | None
) -> dict:
    """Demo_SinglePerson's (C, F, 17, 2) detections triangulated through the Qualisys rig and
    reprojected: the median pixel error per frame, as detected and after
    :func:`repair_left_right` judged with the Qualisys rig (and with ``calibration``, a
    self-calibration, when given), in frames 40-69 (where BlazePose swaps sides) and the rest.
    """
    from epipose_core.cameras.calibration_files import load_calibration
    from epipose_core.evaluation.reference import triangulate_reference
    from epipose_core.people.left_right import repair_left_right

    by_name = {camera.name: camera for camera in load_calibration(qualisys)}
    reference = [by_name[name] for name in DEMO_NAMES]

    def errors(points: np.ndarray, confidence: np.ndarray) -> np.ndarray:
        weights = np.where(confidence >= 0.3, confidence, 0.0)
        per_view = triangulate_reference(points, reference, weights, "dlt").reprojection_px
        return np.nanmedian(per_view.transpose(1, 0, 2).reshape(points.shape[1], -1), axis=1)

    def summary(per_frame: np.ndarray) -> dict:
        swapping = np.zeros(len(per_frame), bool)
        swapping[40:70] = True
        return {"frames_40_69_px": float(np.nanmedian(per_frame[swapping])),
                "other_frames_px": float(np.nanmedian(per_frame[~swapping]))}  # fmt: skip

    results = {"as_detected": summary(errors(points, confidence))}
    judges = {"repaired_with_qualisys": reference}
    if calibration is not None:
        by_name = {camera.name: camera for camera in load_calibration(calibration)}
        judges["repaired_with_self_calibration"] = [by_name[name] for name in DEMO_NAMES]
    for name, cameras in judges.items():
        repair = repair_left_right(cameras, points, confidence)
        results[name] = {**summary(errors(repair.points2d, repair.confidence)),
                         "repairs_per_camera": repair.repairs_per_camera().tolist()}  # fmt: skip
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--draw", type=Path, default=None, help="folder for drawn frames")
    parser.add_argument("--no-tasks", action="store_true", help="skip the Tasks comparison")
    parser.add_argument("--calibration", type=Path, default=None,
                        help="a self-calibration of Demo_SinglePerson to judge left and right "
                        "with too (epipose pipeline --calibration-out)")  # fmt: skip
    arguments = parser.parse_args()
    if pose2sim_demo() is None:
        print("skipped: no Pose2Sim footage (pip download --no-deps pose2sim needs PyPI)")
        return
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    results = {}
    for demo in ("Demo_MultiPerson", "Demo_SinglePerson"):
        folder = CACHE / "Pose2Sim" / demo / "videos"
        if not folder.is_dir():
            print(f"{demo}: skipped, {folder} is absent (unzip it from the cached wheel)")
            continue
        points, confidence = [], []
        for camera in DEMO_NAMES:
            found, first_points, first_confidence = camera_run(
                folder / f"{camera}.mp4", arguments.frames, arguments.draw, not arguments.no_tasks
            )
            results[f"{demo}/{camera}"] = found
            points.append(first_points)
            confidence.append(first_confidence)
            print(f"{demo}/{camera}: {json.dumps(found)}", flush=True)
        if demo == "Demo_SinglePerson":
            qualisys = folder.parent / "calibration" / "Calib.qca.txt"
            repaired = left_right_through_qualisys(
                np.stack(points), np.stack(confidence), qualisys, arguments.calibration
            )
            print(f"left and right, reprojected through Qualisys: {json.dumps(repaired)}")
    tracked = [r["tracked_ms_median"] for k, r in results.items() if "Multi" in k]
    untracked = [r["untracked_ms_median"] for k, r in results.items() if "Multi" in k]
    if tracked:
        print(f"two people, one core: tracked frame {np.median(tracked):.1f} ms (median of the "
              f"cameras' medians), untracked {np.median(untracked):.1f} ms")  # fmt: skip


if __name__ == "__main__":
    main()
