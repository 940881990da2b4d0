"""The mediapipe backend: BlazePose through the Tasks PoseLandmarker, on real footage.

The committed bags/real.mcap (Pose2Sim's Demo_SinglePerson at 270x480) serves wherever
mediapipe is installed; the full-resolution videos of Pose2Sim's demos in bench/.cache serve
where they were fetched (the tests skip otherwise and say how to fetch them).
"""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from io import BytesIO

import numpy as np
import pytest
from repo_paths import BAGS, ROOT

from epipose_core.detectors.backends import BLAZEPOSE_BODY, DetectorSettings, make_detector

POSE2SIM = ROOT / "bench" / ".cache" / "Pose2Sim"
_FETCH = (
    "`pip download --no-deps pose2sim==0.10.49 -d bench/.cache` and unzip the wheel's "
    "Pose2Sim/{demo}/ into bench/.cache (`unzip bench/.cache/pose2sim-0.10.49-py3-none-any.whl "
    "'Pose2Sim/{demo}/*' -d bench/.cache`)"
)
_FRAME_NS = 1_000_000_000 // 60  # the demos are filmed at 60 frames/s


def _video(demo: str, camera: str, first: int, count: int) -> list[np.ndarray]:
    """``count`` BGR frames from ``first`` of a Pose2Sim demo video; skips when it is absent."""
    path = POSE2SIM / demo / "videos" / f"{camera}.mp4"
    if not path.is_file():
        pytest.skip(f"{path.relative_to(ROOT)} is absent: " + _FETCH.format(demo=demo))
    cv2 = pytest.importorskip("cv2")
    capture = cv2.VideoCapture(str(path))
    frames = []
    while len(frames) < first + count:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return frames[first:]


def _real_bag_frames(camera: str, count: int) -> list[np.ndarray]:
    from epipose_ros import conversions
    from epipose_ros.bag import BagReader

    frames = []
    for message in BagReader(BAGS / "real.mcap").messages(
        topics=[f"/{camera}/image_raw/compressed"]
    ):
        frames.append(conversions.image_message_to_array(message.message))
        if len(frames) == count:
            break
    return frames


def _legacy_landmarks(frames: list[np.ndarray]) -> list[np.ndarray | None]:
    """(33, 3) pixels and visibility per frame from mediapipe's legacy ``solutions.pose`` in
    video mode (the backend's former implementation), None where it saw nobody."""
    import mediapipe

    found = []
    with mediapipe.solutions.pose.Pose(static_image_mode=False, model_complexity=1) as pose:
        for frame in frames:
            height, width = frame.shape[:2]
            result = pose.process(np.ascontiguousarray(frame[..., ::-1])).pose_landmarks
            found.append(
                None
                if result is None
                else np.array([[m.x * width, m.y * height, m.visibility] for m in result.landmark])
            )
    return found


def _agreement(frames: list[np.ndarray], backend: str) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the median distance (px) between the backend's BlazePose landmarks 11-32
    and the legacy path's, and the largest visibility difference."""
    detector = make_detector(backend, DetectorSettings(max_people=1))
    legacy = _legacy_landmarks(frames)
    distances, visibility = [], []
    try:
        for index, (frame, old) in enumerate(zip(frames, legacy, strict=True)):
            new = detector.detect(frame, index * _FRAME_NS)
            assert old is not None and len(new.ids) == 1, index  # one person, seen by both
            body = list(BLAZEPOSE_BODY)
            distances.append(
                np.median(np.linalg.norm(new.points[0, 17:] - old[body, :2], axis=-1))
            )
            visibility.append(np.abs(new.confidence[0, 17:] - old[body, 2]).max())
    finally:
        detector.close()
    return np.array(distances), np.array(visibility)


# --- smoke --------------------------------------------------------------------------------


def test_the_bundle_is_built_on_first_use_not_at_import():
    probe = (
        "import sys; import epipose_core.detectors.backends; "
        "from epipose_core.detectors.blazepose import task as b; "
        "assert 'mediapipe' not in sys.modules, 'mediapipe imported'; "
        "assert b.pose_landmarker_bundle.cache_info().currsize == 0, 'bundle built'"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_the_bundle_holds_both_models_with_their_metadata():
    pytest.importorskip("mediapipe")
    from mediapipe.tasks.python.metadata import metadata

    from epipose_core.detectors.blazepose.task import pose_landmarker_bundle

    with zipfile.ZipFile(BytesIO(pose_landmarker_bundle())) as bundle:
        assert sorted(bundle.namelist()) == [
            "pose_detector.tflite",
            "pose_landmarks_detector.tflite",
        ]
        for name, mean, std in (
            ("pose_detector.tflite", 127.5, 127.5),  # pixels to [-1, 1]
            ("pose_landmarks_detector.tflite", 0.0, 255.0),  # to [0, 1]
        ):
            shown = metadata.MetadataDisplayer.with_model_buffer(bundle.read(name))
            normalisation = json.loads(shown.get_metadata_json())["subgraph_metadata"][0]
            options = normalisation["input_tensor_metadata"][0]["process_units"][0]["options"]
            assert (options["mean"], options["std"]) == ([mean], [std]), name


@pytest.mark.parametrize("backend", ["mediapipe", "mediapipe_tasks"])
def test_max_people_below_one_is_refused(backend):
    pytest.importorskip("mediapipe")
    with pytest.raises(ValueError, match="max_people must be 1 or more"):
        make_detector(backend, DetectorSettings(max_people=0))


# --- accuracy -----------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["mediapipe", "mediapipe_tasks"])
def test_one_person_agrees_with_the_legacy_solutions_pose_path_on_the_real_bag(backend):
    """bags/real.mcap, cam01 (270x480): the landmarks lie within 3 px (median) of the legacy
    path's, frame by frame (measured: about 1.7 px), visibilities within 0.25."""
    pytest.importorskip("mediapipe")
    distances, visibility = _agreement(_real_bag_frames("cam01", 15), backend)
    assert np.median(distances) < 3.0 and distances.max() < 6.0, distances.round(2)
    assert visibility.max() < 0.25, visibility.round(2)


@pytest.mark.parametrize("backend", ["mediapipe", "mediapipe_tasks"])
def test_one_person_agrees_with_the_legacy_path_at_full_resolution(backend):
    """Demo_SinglePerson cam01 (1088x1920): within 8 px (median) of the legacy path's landmarks
    on 8 frames (measured: about 5 px; the two paths crop the person a little differently from
    the second frame on), visibilities within 0.25."""
    pytest.importorskip("mediapipe")
    distances, visibility = _agreement(_video("Demo_SinglePerson", "cam01", 0, 8), backend)
    assert np.median(distances) < 8.0 and distances.max() < 15.0, distances.round(2)
    assert visibility.max() < 0.25, visibility.round(2)


def test_two_people_get_two_ids_that_last_on_demo_multiperson():
    """Demo_MultiPerson cam01 from its start (the second person, further back, is found from
    frame 8 on): in frames 20-39 two rows a frame with two distinct ids, the same two all
    along, each following one person (its hips move a few pixels a frame, never to the other
    person); max_people 1 keeps to one row."""
    pytest.importorskip("mediapipe")
    frames = _video("Demo_MultiPerson", "cam01", 0, 40)
    detector = make_detector("mediapipe", DetectorSettings(max_people=4))
    hips: dict[int, list[np.ndarray]] = {}
    try:
        for index, frame in enumerate(frames):
            found = detector.detect(frame, index * _FRAME_NS)
            if index < 20:
                continue
            assert found.points.shape == (2, 39, 2) and found.ids.dtype == np.int64, index
            assert len(set(found.ids.tolist())) == 2, found.ids
            for person, points in zip(found.ids.tolist(), found.points):
                hips.setdefault(person, []).append(points[0])  # H36M 0: the hips' centre
    finally:
        detector.close()
    assert len(hips) == 2, sorted(hips)
    for person, track in hips.items():
        steps = np.linalg.norm(np.diff(track, axis=0), axis=-1)
        assert len(track) == 20 and steps.max() < 40, (person, steps.round(1))
    single = make_detector("mediapipe", DetectorSettings(max_people=1))
    try:
        for index, frame in enumerate(frames[20:23]):
            assert len(single.detect(frame, index * _FRAME_NS).ids) == 1, index
    finally:
        single.close()
