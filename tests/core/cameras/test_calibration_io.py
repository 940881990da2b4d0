"""Calibration files: round trips, foreign formats and the errors for bad files."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from epipose_core import strict_json
from epipose_core.cameras.calibration_files import (
    SCALE_UNITS,
    CalibrationFileError,
    calibration_units,
    load_calibration,
    read_camera_info_yaml,
    read_epipose_json,
    read_opencv_yaml,
    read_pose2sim_toml,
    read_qualisys,
    save_calibration,
    write_camera_info_yaml,
    write_epipose_json,
    write_pose2sim_toml,
)
from epipose_core.cameras.camera import Camera


def _camera(index: int, dist_size: int = 5) -> Camera:
    K = np.array([[600.0 + index, 0.0, 320.5], [0.0, 601.5, 239.25], [0.0, 0.0, 1.0]])
    dist = np.array([-0.11, 0.023, 0.0012, -0.0007, 0.004, 0.0, 0.0, 0.0])[:dist_size]
    rotation = Rotation.from_rotvec([0.1 * index, -0.3, 0.05 + index]).as_matrix()
    return Camera(K, dist, rotation, [0.5 * index, -1.25, 3.0 + index], 640, 480, f"cam{index}")


def _assert_same_camera(read: Camera, written: Camera, pose: bool = True) -> None:
    np.testing.assert_allclose(read.K, written.K, rtol=0, atol=1e-12)
    np.testing.assert_allclose(read.dist, written.dist, rtol=0, atol=1e-12)
    if pose:
        np.testing.assert_allclose(read.R, written.R, rtol=0, atol=1e-12)
        np.testing.assert_allclose(read.t, written.t, rtol=0, atol=1e-12)
    assert (read.width, read.height) == (written.width, written.height)


# --- round trips ---------------------------------------------------------------------------


@pytest.mark.parametrize("dist_size", [0, 4, 5, 8])
def test_epipose_json_round_trip(tmp_path, dist_size):
    cameras = [_camera(0, dist_size), _camera(1, dist_size), _camera(2, dist_size)]
    path = tmp_path / "rig.json"
    write_epipose_json(path, cameras, units="m")
    read = read_epipose_json(path)
    assert [camera.name for camera in read] == ["cam0", "cam1", "cam2"]
    for read_camera, camera in zip(read, cameras):
        _assert_same_camera(read_camera, camera)
    document = json.loads(path.read_text())
    assert document["format"] == "epipose.calibration"
    assert document["version"] == 1
    assert document["units"] == "m"
    assert document["world_frame"] == "cam0"


def test_epipose_json_defaults_missing_pose_to_identity(tmp_path):
    path = tmp_path / "intrinsics.json"
    path.write_text(
        json.dumps({"format": "epipose.calibration", "cameras": [{"K": np.eye(3).tolist()}]})
    )
    (camera,) = read_epipose_json(path)
    np.testing.assert_array_equal(camera.R, np.eye(3))
    np.testing.assert_array_equal(camera.t, np.zeros(3))
    assert camera.name == "cam0"


def test_pose2sim_toml_round_trip(tmp_path):
    cameras = [_camera(0, 4), _camera(1, 4)]
    path = tmp_path / "Calib.toml"
    write_pose2sim_toml(path, cameras)
    read = read_pose2sim_toml(path)
    assert [camera.name for camera in read] == ["cam0", "cam1"]
    for read_camera, camera in zip(read, cameras):
        _assert_same_camera(read_camera, camera)


def test_pose2sim_toml_keeps_the_four_coefficients_it_has(tmp_path):
    # Pose2Sim stores k1, k2, p1, p2; a zero k3 is therefore not lost information.
    camera = Camera(
        _camera(0).K, [-0.1, 0.02, 0.001, 0.002, 0.0], _camera(0).R, _camera(0).t, name="c"
    )
    path = tmp_path / "Calib.toml"
    write_pose2sim_toml(path, [camera])
    (read,) = read_pose2sim_toml(path)
    np.testing.assert_allclose(read.dist, camera.dist[:4], atol=1e-15)
    np.testing.assert_allclose(read.project([[0.3, 0.2, 4.0]]), camera.project([[0.3, 0.2, 4.0]]))


def test_pose2sim_toml_without_distortion_writes_zeros(tmp_path):
    camera = Camera(_camera(0).K, name="plain")
    path = tmp_path / "Calib.toml"
    write_pose2sim_toml(path, [camera])
    (read,) = read_pose2sim_toml(path)
    np.testing.assert_array_equal(read.dist, np.zeros(4))


@pytest.mark.parametrize("name", ["", "front/left", "cam 1"])
def test_pose2sim_toml_round_trip_keeps_any_camera_name(tmp_path, name):
    camera = Camera(_camera(0).K, _camera(0, 4).dist, _camera(0).R, _camera(0).t, name=name)
    path = tmp_path / "Calib.toml"
    write_pose2sim_toml(path, [camera])
    (read,) = read_pose2sim_toml(path)
    _assert_same_camera(read, camera)


@pytest.mark.parametrize("dist_size", [5, 8])
def test_camera_info_yaml_round_trip(tmp_path, dist_size):
    camera = Camera(_camera(0).K, _camera(0, dist_size).dist, width=1280, height=720, name="front")
    path = tmp_path / "front.yaml"
    write_camera_info_yaml(path, camera)
    (read,) = read_camera_info_yaml(path)
    _assert_same_camera(read, camera)
    assert read.name == "front"


def test_camera_info_yaml_uses_the_ros_layout(tmp_path):
    import yaml

    camera = _camera(1, 8)
    path = tmp_path / "cam.yaml"
    write_camera_info_yaml(path, camera)
    document = yaml.safe_load(path.read_text())
    assert document["distortion_model"] == "rational_polynomial"
    assert document["camera_matrix"]["rows"] == 3 and document["camera_matrix"]["cols"] == 3
    assert len(document["projection_matrix"]["data"]) == 12
    assert document["image_width"] == 640


def test_load_and_save_calibration_dispatch_on_the_extension(tmp_path):
    cameras = [_camera(0, 4), _camera(1, 4)]
    for name in ("rig.json", "rig.toml"):
        save_calibration(tmp_path / name, cameras)
        for read_camera, camera in zip(load_calibration(tmp_path / name), cameras):
            _assert_same_camera(read_camera, camera)
    save_calibration(tmp_path / "one.yml", cameras[:1])
    _assert_same_camera(load_calibration(tmp_path / "one.yml")[0], cameras[0], pose=False)


# --- units and scale -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "scale, units, words",
    [
        ("height", "m", "person was scaled to the given height"),
        ("bone_lengths", "m", "bone lengths"),
        ("baseline", "m", "measured baseline"),
        ("unit_baseline", "baseline", "no metric reference"),
    ],
)
def test_a_calibration_says_its_units_and_how_its_scale_was_set(tmp_path, scale, units, words):
    path = tmp_path / "rig.json"
    save_calibration(path, [_camera(0), _camera(1)], scale=scale)
    document = strict_json.loads(path.read_text())
    assert (document["units"], document["scale"]) == (units, scale) == (SCALE_UNITS[scale], scale)
    assert words in document["scale_description"]
    assert calibration_units(path) == units
    assert len(load_calibration(path)) == 2


def test_units_given_without_a_scale_are_written_and_none_means_unknown(tmp_path):
    save_calibration(tmp_path / "given.json", [_camera(0)], units="mm", scale="from a tape")
    document = json.loads((tmp_path / "given.json").read_text())
    assert (document["units"], document["scale_description"]) == ("mm", "from a tape")
    save_calibration(tmp_path / "bare.json", [_camera(0)])
    document = json.loads((tmp_path / "bare.json").read_text())
    assert (document["units"], document["scale"]) == ("unknown", None)
    assert calibration_units(tmp_path / "bare.json") == "unknown"


def test_units_that_contradict_the_scale_are_refused(tmp_path):
    with pytest.raises(ValueError, match="'unit_baseline' is in 'baseline', not in units 'm'"):
        save_calibration(tmp_path / "rig.json", [_camera(0)], units="m", scale="unit_baseline")
    with pytest.raises(ValueError, match="Pose2Sim calibrations are in metres"):
        save_calibration(tmp_path / "rig.toml", [_camera(0)], scale="unit_baseline")
    save_calibration(tmp_path / "rig.toml", [_camera(0)], scale="height")
    assert calibration_units(tmp_path / "rig.toml") == "m"


def test_a_file_written_before_the_scale_was_recorded_still_loads_with_unknown_units(tmp_path):
    camera = _camera(1)
    path = tmp_path / "old.json"
    entry = {"name": "cam1", "width": 640, "height": 480}
    entry |= {key: getattr(camera, key).tolist() for key in ("K", "dist", "R", "t")}
    old = {"format": "epipose.calibration", "version": 1, "units": "unit_baseline",
           "world_frame": "cam1", "cameras": [entry]}  # fmt: skip
    path.write_text(json.dumps(old))
    _assert_same_camera(load_calibration(path)[0], camera)
    # Such files said 'unit_baseline' even when the person's height had made them metric.
    assert calibration_units(path) == "unknown"


def test_foreign_formats_report_their_units(tmp_path):
    qualisys = tmp_path / "Calib_qualisys.qca.txt"
    qualisys.write_text(_qualisys_text())
    assert calibration_units(qualisys) == "m"
    write_camera_info_yaml(tmp_path / "one.yaml", _camera(0))
    assert calibration_units(tmp_path / "one.yaml") == "unknown"


def test_save_calibration_rejects_unknown_extensions_and_multi_camera_yaml(tmp_path):
    with pytest.raises(ValueError, match="one camera"):
        save_calibration(tmp_path / "rig.yaml", [_camera(0), _camera(1)])
    with pytest.raises(ValueError, match=r"write \.json, \.toml or \.yaml"):
        save_calibration(tmp_path / "rig.txt", [_camera(0)])


def test_writes_leave_no_temporary_files(tmp_path):
    save_calibration(tmp_path / "rig.json", [_camera(0)])
    save_calibration(tmp_path / "rig.json", [_camera(1)])  # overwrite
    assert sorted(path.name for path in tmp_path.iterdir()) == ["rig.json"]
    assert load_calibration(tmp_path / "rig.json")[0].name == "cam1"


def test_writing_creates_missing_folders(tmp_path):
    path = tmp_path / "deep" / "er" / "rig.json"
    save_calibration(path, [_camera(0)])
    assert path.is_file()


def test_written_files_have_the_usual_permissions(tmp_path):
    import os

    umask = os.umask(0)
    os.umask(umask)
    save_calibration(tmp_path / "rig.json", [_camera(0)])
    assert (tmp_path / "rig.json").stat().st_mode & 0o777 == 0o666 & ~umask


# --- OpenCV FileStorage --------------------------------------------------------------------


def _write_filestorage(path: Path, entries: dict) -> None:
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in entries.items():
        storage.write(key, value)
    storage.release()


def test_opencv_yaml_with_rotation_matrix(tmp_path):
    camera = _camera(2)
    path = tmp_path / "opencv_cam.yaml"
    _write_filestorage(
        path,
        {
            "image_width": 640,
            "image_height": 480,
            "camera_matrix": camera.K,
            "distortion_coefficients": camera.dist.reshape(1, -1),
            "R": camera.R,
            "T": camera.t.reshape(3, 1),
        },
    )
    assert path.read_text().startswith("%YAML")
    (read,) = load_calibration(path)
    _assert_same_camera(read, camera)
    assert read.name == "opencv_cam"


def test_opencv_yaml_with_rotation_vector_and_alternative_keys(tmp_path):
    camera = _camera(1)
    rvec, _ = cv2.Rodrigues(camera.R)
    path = tmp_path / "intrinsics.yml"
    _write_filestorage(
        path, {"cameraMatrix": camera.K, "distCoeffs": camera.dist, "rvec": rvec, "tvec": camera.t}
    )
    (read,) = read_opencv_yaml(path)
    np.testing.assert_allclose(read.K, camera.K, atol=1e-12)
    np.testing.assert_allclose(read.R, camera.R, atol=1e-9)
    np.testing.assert_allclose(read.t, camera.t, atol=1e-12)
    assert (read.width, read.height) == (0, 0)


def test_opencv_yaml_with_intrinsics_only(tmp_path):
    path = tmp_path / "k.yaml"
    _write_filestorage(path, {"K": _camera(0).K})
    (read,) = load_calibration(path)
    np.testing.assert_array_equal(read.R, np.eye(3))
    assert read.dist.size == 0


def test_opencv_yaml_without_camera_matrix_raises(tmp_path):
    path = tmp_path / "nothing.yaml"
    _write_filestorage(path, {"something": np.eye(2)})
    with pytest.raises(CalibrationFileError, match="nothing.yaml: no camera matrix"):
        load_calibration(path)


# --- Qualisys ------------------------------------------------------------------------------

_QUALISYS_ROTATION = Rotation.from_euler("xyz", [100.0, -20.0, 35.0], degrees=True).as_matrix()
_QUALISYS_POSITION_MM = np.array([2500.0, -1200.0, 1800.0])


def _qualisys_text(active: str = "1", with_video: bool = True) -> str:
    m = _QUALISYS_ROTATION
    rotation = " ".join(
        f'r{row + 1}{col + 1}="{m[row, col]:.15f}"' for row in range(3) for col in range(3)
    )
    x, y, z = _QUALISYS_POSITION_MM
    video = '<fov_video left="0" top="0" right="1919" bottom="1087" />' if with_video else ""
    return f"""<?xml version="1.0" encoding="UTF-8" standalone="no" ?>
<calibration source="test" created="2024-01-01" qtm-version="2023.1" type="regular">
  <results std-dev="0.3" min-max-diff="0.5" />
  <cameras>
    <camera active="{active}" pointcount="1000" avg-residual="0.2" serial="28543"
            model="Miqus Video" viewrotation="0">
      <fov_marker left="0" top="0" right="1919" bottom="1087" />
      {video}
      <transform x="{x}" y="{y}" z="{z}" {rotation} />
      <intrinsic focallength="6.3" sensorMinU="0" sensorMaxU="122816" sensorMinV="0"
                 sensorMaxV="69632" focalLengthU="96000" focalLengthV="96064"
                 centerPointU="61440" centerPointV="34816" skew="0"
                 radialDistortion1="-0.21" radialDistortion2="0.05" radialDistortion3="0.001"
                 tangentalDistortion1="0.0004" tangentalDistortion2="-0.0002" />
    </camera>
  </cameras>
</calibration>
"""


def test_qualisys_reads_intrinsics_in_sixty_fourths_of_a_pixel(tmp_path):
    path = tmp_path / "Calib_qualisys.qca.txt"
    path.write_text(_qualisys_text())
    (camera,) = load_calibration(path)
    expected = np.array(
        [[96000 / 64, 0.0, 61440 / 64], [0.0, 96064 / 64, 34816 / 64], [0.0, 0.0, 1.0]]
    )
    np.testing.assert_allclose(camera.K, expected)
    np.testing.assert_allclose(camera.dist, [-0.21, 0.05, 0.0004, -0.0002, 0.001])
    assert (camera.width, camera.height) == (1920, 1088)
    assert camera.name == "28543"


def test_qualisys_pose_follows_the_documented_conversion(tmp_path):
    path = tmp_path / "Calib_qualisys.qca.txt"
    path.write_text(_qualisys_text())
    (camera,) = read_qualisys(path)
    flip = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(camera.R, flip @ _QUALISYS_ROTATION, atol=1e-12)
    np.testing.assert_allclose(
        camera.t, flip @ (-_QUALISYS_ROTATION @ (_QUALISYS_POSITION_MM / 1000.0)), atol=1e-12
    )


def test_qualisys_skips_inactive_cameras(tmp_path):
    path = tmp_path / "inactive.qca.txt"
    path.write_text(_qualisys_text(active="0"))
    with pytest.raises(CalibrationFileError, match="inactive.qca.txt: holds no active cameras"):
        load_calibration(path)


def test_qualisys_without_fov_video_has_unknown_size(tmp_path):
    path = tmp_path / "novideo.qca.txt"
    path.write_text(_qualisys_text(with_video=False))
    (camera,) = load_calibration(path)
    assert (camera.width, camera.height) == (0, 0)


def test_qualisys_with_a_missing_number_raises(tmp_path):
    path = tmp_path / "broken.qca.txt"
    path.write_text(_qualisys_text().replace('focalLengthU="96000"', ""))
    with pytest.raises(CalibrationFileError, match="broken.qca.txt: camera 28543: missing"):
        load_calibration(path)


# --- corrupt and unknown files -------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("bad.json", "{not json", "not valid JSON"),
        ("other.json", '{"format": "something.else", "cameras": []}', "'format' is"),
        ("future.json", '{"format": "epipose.calibration", "version": 99}', "version 99"),
        ("empty.json", '{"format": "epipose.calibration", "cameras": []}', "holds no cameras"),
        ("nok.json", '{"format": "epipose.calibration", "cameras": [{}]}', "camera 0"),
        (
            "badk.json",
            '{"format": "epipose.calibration", "cameras": [{"K": [[1, 2], [3, 4]]}]}',
            r"camera 0: K must be \(3, 3\)",
        ),
        ("bad.toml", "[cam\nmatrix = ", "not valid TOML"),
        ("empty.toml", "[metadata]\nadjusted = false\n", "holds no camera tables"),
        ("nomatrix.toml", "[cam_1]\nrotation = [0.0, 0.0, 0.0]\n", "camera cam_1 lacks"),
        (
            "fisheye.toml",
            "[c]\nmatrix = [[1.0,0,0],[0,1.0,0],[0,0,1.0]]\nrotation = [0.0,0,0]\n"
            "translation = [0.0,0,0]\nfisheye = true\n",
            "fisheye",
        ),
        ("bad.yaml", "camera_matrix: [1, 2\n", "not valid YAML"),
        ("notros.yaml", "foo: 1\n", "no 'camera_matrix'"),
        ("short.yaml", "camera_matrix: {rows: 3, cols: 3, data: [1, 2, 3]}\n", "holds 3 values"),
        (
            "fisheye.yaml",
            "camera_matrix: {rows: 3, cols: 3, data: [1, 0, 0, 0, 1, 0, 0, 0, 1]}\n"
            "distortion_model: equidistant\ndistortion_coefficients: {data: [0.1, 0, 0, 0]}\n",
            "not an OpenCV pinhole model",
        ),
        ("bad.qca.txt", "<calibration><cameras>", "not valid XML"),
        ("calib.rig", "whatever", "unknown calibration format"),
    ],
)
def test_corrupt_or_unknown_files_raise_calibration_file_error_naming_the_file(
    tmp_path, name, content, message
):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(CalibrationFileError, match=message) as caught:
        load_calibration(path)
    assert str(path) in str(caught.value)


def test_missing_file_raises_calibration_file_error(tmp_path):
    with pytest.raises(CalibrationFileError, match="no such file"):
        load_calibration(tmp_path / "absent.json")


def test_calibration_file_error_is_a_value_error():
    assert issubclass(CalibrationFileError, ValueError)


def test_corrupt_opencv_yaml_raises_calibration_file_error(tmp_path):
    path = tmp_path / "corrupt.yaml"
    path.write_text("%YAML:1.0\n---\ncamera_matrix: [1, 2\n  ::: bad\n")
    with pytest.raises(CalibrationFileError, match="corrupt.yaml"):
        load_calibration(path)


def test_opencv_yaml_with_distortion_as_a_plain_sequence(tmp_path):
    path = tmp_path / "sequence.yaml"
    path.write_text(
        "%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
        "   data: [ 500., 0., 320., 0., 500., 240., 0., 0., 1. ]\n"
        "distortion_coefficients: [ -0.2, 0.05, 0.001, 0.002, 0.0 ]\n"
    )
    (camera,) = load_calibration(path)
    np.testing.assert_allclose(camera.dist, [-0.2, 0.05, 0.001, 0.002, 0.0])


def test_pose2sim_toml_with_a_bad_matrix_raises_calibration_file_error(tmp_path):
    path = tmp_path / "badmatrix.toml"
    path.write_text("[c]\nmatrix = [[1.0, 2.0], [3.0, 4.0]]\nrotation = [0.0, 0.0, 0.0]\n"
                    "translation = [0.0, 0.0, 0.0]\n")  # fmt: skip
    with pytest.raises(CalibrationFileError, match="badmatrix.toml"):
        load_calibration(path)


def test_epipose_json_that_is_not_an_object_raises_calibration_file_error(tmp_path):
    path = tmp_path / "array.json"
    path.write_text("[1, 2, 3]")
    with pytest.raises(CalibrationFileError, match="array.json"):
        load_calibration(path)
