"""BlazePose's image geometry (epipose_core.detectors.blazepose.geometry): anchors, decoding,
weighted non-maximum suppression and rotated regions, against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.detectors.blazepose.geometry import (
    Region,
    Window,
    decode_detections,
    detector_windows,
    region_from_keypoints,
    ssd_anchors,
    weighted_nms,
)

# --- shapes -------------------------------------------------------------------------------


def test_the_detector_has_2254_anchors_in_its_output_order():
    anchors = ssd_anchors()
    # 28 x 28 cells x 2, 14 x 14 x 2, then the three stride-32 layers share 7 x 7 cells x 6
    assert anchors.shape == (28 * 28 * 2 + 14 * 14 * 2 + 7 * 7 * 6, 2) == (2254, 2)
    np.testing.assert_allclose(anchors[0], anchors[1])  # two anchors per cell
    np.testing.assert_allclose(anchors[0], [0.5 / 28, 0.5 / 28])
    np.testing.assert_allclose(anchors[2], [1.5 / 28, 0.5 / 28])  # row by row, x first
    np.testing.assert_allclose(anchors[1568], [0.5 / 14, 0.5 / 14])
    np.testing.assert_allclose(anchors[-1], [6.5 / 7, 6.5 / 7])


def test_windows_cover_a_portrait_frame_whole_and_in_tiles():
    whole, *tiles = detector_windows(1088, 1920, 3)
    np.testing.assert_allclose(whole.origin, [-416, 0])
    assert whole.side == 1920
    assert [tile.side for tile in tiles] == [1088] * 3
    np.testing.assert_allclose([tile.origin[1] for tile in tiles], [0, 416, 832])
    assert len(detector_windows(640, 640, 3)) == 1  # a square frame needs no tiles


# --- accuracy -----------------------------------------------------------------------------


def test_decoding_puts_a_box_and_its_keypoints_about_their_anchor():
    anchors = ssd_anchors()
    regressors = np.zeros((len(anchors), 12))
    logits = np.full(len(anchors), -10.0)
    regressors[5] = [22.4, -11.2, 44.8, 22.4, 0, 0, 22.4, 0, 0, 0, 0, 0]  # in input pixels
    logits[5] = 2.0
    boxes, keypoints, scores = decode_detections(regressors, logits, anchors)
    centre = anchors[5] + [0.1, -0.05]
    np.testing.assert_allclose(boxes, [[*(centre - [0.1, 0.05]), *(centre + [0.1, 0.05])]])
    np.testing.assert_allclose(keypoints[0, 0], anchors[5])
    np.testing.assert_allclose(keypoints[0, 1], anchors[5] + [0.1, 0])
    np.testing.assert_allclose(scores, [1 / (1 + np.exp(-2.0))])


def test_weighted_nms_merges_overlapping_boxes_by_score_and_keeps_apart_ones():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [50, 50, 60, 60]], float)
    keypoints = np.array([[[0, 0]], [[3, 0]], [[55, 55]]], float)
    scores = np.array([0.9, 0.3, 0.6])
    merged, points, merged_scores = weighted_nms(boxes, keypoints, scores, iou=0.3)
    np.testing.assert_allclose(merged[0], [0.25, 0, 10.25, 10])  # 0.75 / 0.25 weights
    np.testing.assert_allclose(points[0, 0], [0.75, 0])
    np.testing.assert_allclose(merged_scores, [0.9, 0.6])
    np.testing.assert_allclose(merged[1], boxes[2])


def test_a_region_is_turned_so_that_the_head_point_is_above_the_centre():
    upright = region_from_keypoints(np.array([100.0, 200.0]), np.array([100.0, 160.0]))
    assert upright.angle == pytest.approx(0.0) and upright.side == pytest.approx(100.0)
    lying = region_from_keypoints(np.array([100.0, 200.0]), np.array([140.0, 200.0]))
    assert lying.angle == pytest.approx(np.pi / 2)
    # the crop's top centre is where the head is
    np.testing.assert_allclose(lying.to_image(np.array([128.0, 0.0]), 256), [150.0, 200.0])
    np.testing.assert_allclose(upright.to_image(np.array([128.0, 0.0]), 256), [100.0, 150.0])


def test_a_crop_shows_what_to_image_says_it_shows():
    image = np.zeros((300, 400, 3), np.uint8)
    image[118:123, 248:253] = 255  # a bright square about (250, 120)
    region = Region(np.array([230.0, 140.0]), 120.0, np.radians(30))
    crop = region.crop(image, 64)
    bright = np.argwhere(crop[..., 0] > 128).mean(0)[::-1]  # (x, y) in the crop
    np.testing.assert_allclose(region.to_image(bright, 64), [250, 120], atol=1.5)
    corners = region.corners()
    np.testing.assert_allclose(np.linalg.norm(corners[1] - corners[0]), 120.0)


def test_a_window_maps_its_unit_square_to_image_pixels():
    window = Window(np.array([-416.0, 0.0]), 1920.0)
    np.testing.assert_allclose(window.to_image(np.array([0.5, 0.5])), [544.0, 960.0])
    image = np.full((1920, 1088, 3), 200, np.uint8)
    crop = window.crop(image)
    assert crop.shape == (224, 224, 3)
    assert crop[112, 2].max() == 0 and crop[112, 112].min() == 200  # letterbox padding


# --- exceptions ---------------------------------------------------------------------------


def test_outputs_of_the_wrong_shape_are_refused():
    anchors = ssd_anchors()
    with pytest.raises(ValueError, match="2254 anchors need regressors"):
        decode_detections(np.zeros((100, 12)), np.zeros(100), anchors)
