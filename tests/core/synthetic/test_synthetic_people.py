"""Synthetic scenes with several people and cameras whose clocks disagree (issue 12): the
crowd's motion, its rendering with mutual occlusion, and `epipose bag synth --people N
--time-offsets ...` bags."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.synthetic import (
    Room,
    crossing_paths,
    render_people_view,
    render_person_view,
    render_room,
    ring_of_cameras,
    walking_people,
    walking_person,
)
from epipose_ros import conversions
from epipose_ros.bag import BagReader
from epipose_ros.cli import main
from epipose_ros.commands.make_bags import (
    GROUND_TRUTH_TOPIC,
    START_NS,
    TIME_OFFSETS_TOPIC,
    SynthOptions,
    reference_time_offsets,
    synthesize_bag,
)

FPS = 30.0
OFFSETS_MS = (0.0, 17.0, -33.0)
OPTIONS = SynthOptions(
    cameras=3, frames=16, width=128, height=96, seed=0, people=3, time_offsets_ms=OFFSETS_MS
)


def _rig(options: SynthOptions):
    """The cameras synthesize_bag puts on its ring."""
    names = [f"cam{index}" for index in range(options.cameras)]
    size = (options.width, options.height)
    return ring_of_cameras(
        options.cameras, jitter=0.15, seed=options.seed, image_size=size,
        focal_px=0.9 * options.width, names=names,
    )  # fmt: skip


def _true_ns(frame: int) -> int:
    return START_NS + round(frame * 1e9 / FPS)


@pytest.fixture(scope="module")
def crowd() -> np.ndarray:
    return walking_people(3, 300, seed=4)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    return synthesize_bag(tmp_path_factory.mktemp("people") / "people.mcap", OPTIONS)


@pytest.fixture(scope="module")
def messages(bag):
    return list(BagReader(bag).messages())


# --- motion ------------------------------------------------------------------------------


def test_walking_people_shapes_and_floor(crowd):
    assert crowd.shape == (3, 300, 17, 3)
    assert np.isfinite(crowd).all()
    assert (crowd[..., 2] >= 0).all()
    assert np.linalg.norm(crowd[:, :, 0, :2], axis=-1).max() < 2.0  # inside the ring of 4 m


def test_people_differ_a_little_in_stature(crowd):
    thigh = np.linalg.norm(crowd[:, :, 2] - crowd[:, :, 1], axis=-1).mean(axis=1)  # (3,)
    assert thigh.max() / thigh.min() > 1.02
    assert thigh.max() / thigh.min() < 1.25


def test_people_pass_closely_but_never_overlap(crowd):
    pelvis = crowd[:, :, 0, :2]
    first, second = np.triu_indices(3, k=1)
    distance = np.linalg.norm(pelvis[first] - pelvis[second], axis=-1)  # (pairs, F)
    assert distance.min() > 0.3
    assert distance.min() < 0.8


def test_paths_cross_in_space_at_different_times(crowd):
    pelvis = crowd[:, :, 0, :2]
    crossings = 0
    for a, b in zip(*np.triu_indices(3, k=1)):
        apart = np.linalg.norm(pelvis[a][:, None] - pelvis[b][None], axis=-1)  # (F, F)
        when_a, when_b = np.nonzero(apart < 0.1)
        crossings += bool(len(when_a)) and np.abs(when_a - when_b).min() > 0.5 * FPS
    assert crossings >= 1


def test_crossing_paths_keep_their_clearance_for_many_people():
    paths = crossing_paths(5, 200, clearance=0.5, seed=1)
    first, second = np.triu_indices(5, k=1)
    assert np.linalg.norm(paths[first] - paths[second], axis=-1).min() >= 0.5


def test_one_person_is_the_single_person_motion():
    np.testing.assert_array_equal(
        walking_people(1, 40, fps=25.0, seed=3), walking_person(40, fps=25.0, seed=3)[None]
    )


def test_walking_people_is_seeded():
    np.testing.assert_array_equal(walking_people(2, 20, seed=5), walking_people(2, 20, seed=5))
    assert not np.allclose(walking_people(2, 20, seed=5), walking_people(2, 20, seed=6))


@pytest.mark.parametrize(
    ("arguments", "message"),
    [((0, 10), "at least 1 person"), ((2, 10, [1.7]), "need 2 statures")],
)
def test_walking_people_refuses_bad_arguments(arguments, message):
    with pytest.raises(ValueError, match=message):
        walking_people(*arguments)


# --- rendering ---------------------------------------------------------------------------


def test_render_of_one_person_is_render_person_view(crowd):
    camera = _rig(OPTIONS)[0]
    room = Room(seed=0)
    np.testing.assert_array_equal(
        render_people_view(camera, crowd[:1, 0], room),
        render_person_view(camera, crowd[0, 0], room),
    )


def test_wrong_people_shape_raises():
    with pytest.raises(ValueError, match=r"\(P, 17, 3\)"):
        render_people_view(_rig(OPTIONS)[0], np.zeros((17, 3)))


def test_a_nearer_person_hides_a_farther_one_in_some_view():
    """Pixels where a person alone is drawn but the scene shows something else are the
    nearer person's: the spheres of everyone share one z-buffer."""
    people = walking_people(3, OPTIONS.frames, seed=OPTIONS.seed)
    room = Room(seed=OPTIONS.seed)
    occluded = 0
    for camera in _rig(OPTIONS):
        background = render_room(camera, room).astype(int)
        for frame in range(0, OPTIONS.frames, 3):
            scene = people[:, frame]
            both = render_people_view(camera, scene, room, shadow=False).astype(int)
            alone = [
                render_people_view(camera, scene[i : i + 1], room, shadow=False).astype(int)
                for i in range(3)
            ]
            depth = camera.to_camera_frame(scene[:, 0])[:, 2]  # pelvis depth per person
            for far in range(3):
                drawn = np.abs(alone[far] - background).sum(-1) > 30
                hidden = drawn & (np.abs(both - alone[far]).sum(-1) > 30)
                if hidden.sum() < 20:
                    continue
                near = [j for j in range(3) if j != far and depth[j] < depth[far]]
                assert near, "only a nearer person may hide another"
                shows_near = np.any(
                    [np.abs(both - alone[j]).sum(-1)[hidden] <= 30 for j in near], axis=0
                )
                assert shows_near.mean() > 0.9
                occluded += 1
    assert occluded >= 1


# --- bags --------------------------------------------------------------------------------


def test_the_truth_has_one_row_per_person_with_its_id(messages):
    truths = [item.message for item in messages if item.topic == GROUND_TRUTH_TOPIC]
    assert len(truths) == OPTIONS.cameras * OPTIONS.frames  # every camera stamp differs
    for truth in truths:
        reading = conversions.read_pose3d(truth)
        assert reading.points.shape == (3, 17, 3)
        assert reading.ids.tolist() == [0, 1, 2]


def test_camera_stamps_are_true_time_plus_their_offset(messages):
    for index, offset in enumerate(OFFSETS_MS):
        for suffix in ("camera_info", "image_raw/compressed"):
            items = [item for item in messages if item.topic == f"/cam{index}/{suffix}"]
            expected = [_true_ns(k) + round(offset * 1e6) for k in range(OPTIONS.frames)]
            stamps = [conversions.stamp_to_ns(item.message.header.stamp) for item in items]
            assert stamps == expected
            assert [item.log_time_ns for item in items] == expected


def test_every_image_stamp_has_the_truth_at_its_true_time(messages):
    people = walking_people(3, OPTIONS.frames, seed=OPTIONS.seed)
    truth = {
        conversions.stamp_to_ns(item.message.header.stamp): item.message
        for item in messages
        if item.topic == GROUND_TRUTH_TOPIC
    }
    for offset in OFFSETS_MS:
        for frame in range(OPTIONS.frames):
            stamp = _true_ns(frame) + round(offset * 1e6)
            points = conversions.read_pose3d(truth[stamp]).points
            np.testing.assert_allclose(points, people[:, frame], atol=1e-6)


def test_messages_are_in_log_time_order_and_cameras_in_camera_order(bag, messages):
    times = [item.log_time_ns for item in messages]
    assert times == sorted(times)
    assert min(times) == START_NS - 33_000_000  # the rig comes first, at the earliest stamp
    topics = [topic.name for topic in BagReader(bag).topics()]
    cameras = [name.split("/")[1] for name in topics if name.endswith("/camera_info")]
    assert cameras == ["cam0", "cam1", "cam2"]


def test_reference_offsets_read_back(bag, messages):
    assert reference_time_offsets(bag) == {"cam0": 0.0, "cam1": 0.017, "cam2": -0.033}
    assert sum(item.topic == TIME_OFFSETS_TOPIC for item in messages) == 3


def test_default_bag_is_the_single_person_bag_of_old(tmp_path):
    """People 1 and no offsets: the messages of the single-person writer, in its order."""
    options = SynthOptions(cameras=2, frames=3, width=64, height=48, seed=3)
    assert options == SynthOptions(
        cameras=2, frames=3, width=64, height=48, seed=3, people=1, time_offsets_ms=None
    )
    items = list(BagReader(synthesize_bag(tmp_path / "one.mcap", options)).messages())
    again = list(BagReader(synthesize_bag(tmp_path / "again.mcap", options)).messages())
    assert items == again  # messages, not bytes: rclpy leaves CDR padding uninitialised
    assert reference_time_offsets(tmp_path / "one.mcap") == {}
    joints = walking_person(3, fps=FPS, seed=3)
    room = Room(seed=3)
    expected_topics = ["/epipose/reference_extrinsics", "/epipose/reference_tf"]
    for _ in range(3):
        expected_topics.append(GROUND_TRUTH_TOPIC)
        for camera in ("cam0", "cam1"):
            expected_topics += [f"/{camera}/camera_info", f"/{camera}/image_raw/compressed"]
    assert [item.topic for item in items] == expected_topics
    truths = [item for item in items if item.topic == GROUND_TRUTH_TOPIC]
    for frame, item in enumerate(truths):
        header = conversions.header(_true_ns(frame), "world")
        assert item.message == conversions.pose3d_to_cloud(joints[frame][None], None, header)
    for camera in _rig(options):
        images = [item for item in items if item.topic == f"/{camera.name}/image_raw/compressed"]
        for frame, item in enumerate(images):
            pixels = render_person_view(camera, joints[frame], room)
            header = item.message.header
            assert item.message == conversions.array_to_compressed(pixels, header, 85)


def test_equal_offsets_share_one_truth_per_stamp(tmp_path):
    options = SynthOptions(
        cameras=2, frames=2, width=32, height=32, people=2, time_offsets_ms=(5, 5)
    )
    items = list(BagReader(synthesize_bag(tmp_path / "equal.mcap", options)).messages())
    truths = [item for item in items if item.topic == GROUND_TRUTH_TOPIC]
    assert [item.log_time_ns for item in truths] == [_true_ns(k) + 5_000_000 for k in range(2)]


# --- validation and the command line -----------------------------------------------------


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"people": 0}, "at least 1 person"),
        ({"time_offsets_ms": (0.0, 17.0)}, "one value per camera: got 2 for 3 cameras"),
        ({"time_offsets_ms": (0.0, float("nan"), 1.0)}, "finite"),
        ({"time_offsets_ms": (0.0, 1000 / 30, 5.0)}, "on one stamp"),
    ],
)
def test_synth_options_refuse(options, message):
    with pytest.raises(ValueError, match=message):
        SynthOptions(cameras=3, frames=5, **options)


def test_cli_names_the_count_of_offsets(tmp_path, capsys):
    out = str(tmp_path / "x.mcap")
    assert main(["bag", "synth", "--out", out, "--cameras", "3", "--time-offsets", "0,1"]) == 2
    assert "got 2 for 3 cameras" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["bag", "synth", "--out", out, "--time-offsets", "0,soon"])
    assert "comma-separated milliseconds" in capsys.readouterr().err


def test_cli_passes_people_and_offsets(tmp_path):
    out = tmp_path / "cli.mcap"
    arguments = ["--cameras", "2", "--frames", "2", "--width", "32", "--height", "32"]
    command = ["bag", "synth", "--out", str(out), *arguments, "--people", "2"]
    assert main([*command, "--time-offsets=-4,6"]) == 0
    assert reference_time_offsets(out) == {"cam0": -0.004, "cam1": 0.006}
    truth = next(BagReader(out).messages(topics=[GROUND_TRUTH_TOPIC])).message
    assert conversions.read_pose3d(truth).ids.tolist() == [0, 1]
