"""Newton undistortion against OpenCV's: every lens model it takes, missing points, fallbacks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from epipose_core.cameras.camera import Camera, undistort_views
from epipose_core.cameras.distortion import undistort_newton

# A skew entry, which OpenCV's projection and undistortion both ignore: so must Newton.
K = np.array([[1100.0, 0.8, 540.0], [0.0, 1095.0, 960.0], [0.0, 0.0, 1.0]])
LENSES = {
    "radial k1 k2": [-0.12, 0.03, 0.0, 0.0],
    "Qualisys cam01 (Pose2Sim demo)": [-0.046183, 0.139983, 0.000608, 0.00069, 0.0],
    "strong barrel with k3": [-0.3, 0.1, 0.001, -0.002, -0.02],
    "rational": [0.2, -0.05, 0.0005, -0.0007, 0.001, 0.4, -0.02, 0.003],
}


def _opencv(pixels: np.ndarray, camera_matrix: np.ndarray, dist) -> np.ndarray:
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14)
    return cv2.undistortPoints(
        pixels.reshape(-1, 1, 2), camera_matrix, np.asarray(dist), None, None, criteria=criteria
    ).reshape(-1, 2)


def _lens_pixels(rng, n_points: int, camera_matrix=K, dist=None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) distorted pixels of a 1080x1920 portrait image and their (N, 2) normalized truth:
    points the lens maps into the image, where its model is invertible."""
    truth = rng.uniform([-0.5, -0.85], [0.5, 0.85], size=(n_points, 2))
    rays = np.column_stack([truth, np.ones(n_points)])
    zero = np.zeros(3)
    lens = np.asarray(LENSES["radial k1 k2"] if dist is None else dist, dtype=float)
    pixels, _ = cv2.projectPoints(rays, zero, zero, camera_matrix, lens)
    return pixels.reshape(-1, 2), truth


@pytest.mark.parametrize("name", list(LENSES))
def test_newton_matches_opencv_over_the_whole_image(name, rng):
    # more points than a block, so that the blocks join up
    pixels, truth = _lens_pixels(rng, 20000, dist=LENSES[name])
    normalized, unsolved = undistort_newton(pixels[None], [K], [np.asarray(LENSES[name])])
    assert not unsolved.any()
    np.testing.assert_allclose(normalized[0], truth, atol=1e-11)
    np.testing.assert_allclose(normalized[0], _opencv(pixels, K, LENSES[name]), atol=1e-10)


@pytest.mark.parametrize("name", list(LENSES))
def test_float32_newton_is_within_float32_precision_and_reports_the_same_fallbacks(name, rng):
    pixels, truth = _lens_pixels(rng, 20000, dist=LENSES[name])
    pixels[7] = np.nan
    lens = [np.asarray(LENSES[name])]
    normalized, unsolved = undistort_newton(pixels[None], [K], lens, exact=False)
    assert normalized.dtype == np.float64 and not unsolved.any()
    assert np.isnan(normalized[0, 7]).all()
    error = np.abs(normalized[0] - truth)
    assert np.nanmax(error) < 5e-7  # 5e-4 px at this focal length
    assert np.nanmax(error) > 1e-12  # it did stop at float32 (exact gives 1e-12)
    # strong barrel lens, a point far outside the image: unsolved in float32 too
    far = np.array([[540.0 + 4000.0, 960.0 + 3000.0], [600.0, 1000.0]])
    barrel = np.array([-0.6, 0.2, 0.0, 0.0, 0.0])
    _, unsolved = undistort_newton(far[None], [K], [barrel], max_steps=3, exact=False)
    assert unsolved[0].tolist() == [True, False]


def test_newton_undistorts_several_cameras_with_their_own_lenses(rng):
    lenses = [np.asarray(LENSES[name]) for name in LENSES]
    intrinsics = [K * np.array([[1.0 + 0.1 * i], [1.0 - 0.05 * i], [1.0]]) for i in range(4)]
    for matrix in intrinsics:
        matrix[2, 2] = 1.0
    views = [_lens_pixels(rng, 500, matrix, lens) for matrix, lens in zip(intrinsics, lenses)]
    normalized, _ = undistort_newton(np.stack([pixels for pixels, _ in views]), intrinsics, lenses)
    np.testing.assert_allclose(normalized, np.stack([truth for _, truth in views]), atol=1e-11)


def test_missing_and_infinite_pixels_come_out_nan_and_the_rest_untouched():
    pixels = np.array([[540.0, 960.0], [np.nan, 10.0], [np.inf, 5.0], [100.0, -np.inf], [9, 90]])
    normalized, unsolved = undistort_newton(pixels[None], [K], [np.asarray(LENSES["rational"])])
    assert np.isnan(normalized[0, 1:4]).all()
    assert np.isfinite(normalized[0, [0, 4]]).all()
    assert not unsolved.any()
    np.testing.assert_allclose(normalized[0, 0], [0.0, 0.0], atol=1e-12)


def test_points_newton_cannot_solve_are_reported_and_the_camera_falls_back_to_opencv(rng):
    # Far outside the image of a strong barrel lens the model folds back: Newton diverges.
    lens = np.array([-0.6, 0.2, 0.0, 0.0, 0.0])
    far = np.array([[540.0 + 4000.0, 960.0 + 3000.0], [600.0, 1000.0]])
    _, unsolved = undistort_newton(far[None], [K], [lens], max_steps=3)
    assert unsolved[0].tolist() == [True, False]
    # enough points for the camera to take Newton's route, the far one among them
    pixels = np.vstack([far, _lens_pixels(rng, 4000, dist=lens)[0]])
    np.testing.assert_allclose(
        Camera(K, lens).undistort(pixels), _opencv(pixels, K, lens), atol=1e-9
    )


def test_few_points_go_through_opencv_and_agree_with_newton(rng):
    pixels, truth = _lens_pixels(rng, 3000, dist=LENSES["rational"])
    camera = Camera(K, LENSES["rational"])
    np.testing.assert_allclose(camera.undistort(pixels[:17]), truth[:17], atol=1e-10)
    np.testing.assert_allclose(camera.undistort(pixels)[:17], truth[:17], atol=1e-11)


def test_undistort_views_sends_thin_prism_lenses_to_opencv_and_the_rest_to_newton(rng):
    thin_prism = np.array([-0.1, 0.02, 0.001, 0.0, 0.0, 0.0, 0.0, 0.0, 1e-3, 0, -1e-3, 0])
    cameras = [Camera(K, LENSES["radial k1 k2"]), Camera(K, thin_prism), Camera(K)]
    pixels = np.stack([_lens_pixels(rng, 300)[0] for _ in cameras]).reshape(3, 30, 10, 2)
    pixels[1, 0, 0] = np.nan
    normalized = undistort_views(cameras, pixels)
    assert normalized.shape == pixels.shape
    for c, camera in enumerate(cameras):
        expected = _opencv(pixels[c].reshape(-1, 2), K, camera.dist if camera.dist.size else [])
        np.testing.assert_allclose(normalized[c].reshape(-1, 2), expected, atol=1e-10)


def _fold_radius(lens: list[float]) -> float:
    """The undistorted radius up to which the radial model r g(r^2) rises (inf if it always
    does within 3), where its inverse is unique."""
    k1, k2, _, _, k3, *rational = lens + [0.0] * 3
    k4, k5, k6 = rational[:3]
    r = np.linspace(0.0, 3.0, 3001)
    r2 = r * r
    distorted = (
        r * (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    )
    falling = np.flatnonzero(np.diff(distorted) <= 0)
    return float(r[falling[0]]) if falling.size else np.inf


def test_newton_refuses_lens_models_it_does_not_solve():
    with pytest.raises(ValueError, match="coefficients"):
        undistort_newton(np.zeros((1, 2, 2)), [K], [np.zeros(14)])


@settings(deadline=None, max_examples=40)
@given(
    focal=st.floats(300.0, 2000.0),
    radial=st.tuples(*[st.floats(-1.0, 1.0)] * 3),
    tangential=st.tuples(*[st.floats(-1.0, 1.0)] * 2),
    rational=st.booleans(),
    seed=st.integers(0, 2**31),
)
def test_property_newton_inverts_opencv_projection_for_real_lens_ranges(
    focal, radial, tangential, rational, seed
):
    # Coefficient ranges of real calibrations (wide-angle barrel to mild pincushion).
    k1, k2, k3 = 0.3 * radial[0], 0.1 * radial[1], 0.02 * radial[2]
    p1, p2 = 2e-3 * tangential[0], 2e-3 * tangential[1]
    lens = [k1, k2, p1, p2, k3] + ([0.1 * radial[0], 0.02 * radial[1], 0.0] if rational else [])
    camera_matrix = np.array([[focal, 0.0, 540.0], [0.0, focal, 960.0], [0.0, 0.0, 1.0]])
    pixels, truth = _lens_pixels(np.random.default_rng(seed), 200, camera_matrix, lens)
    # Strong barrel lenses fold (r g(r^2) falls again far out): a point beyond the fold shares
    # its pixel with one inside it, and no undistortion can tell them apart.
    inside = np.linalg.norm(truth, axis=1) < 0.95 * _fold_radius(lens)
    assume(inside.mean() > 0.5)
    pixels, truth = pixels[inside], truth[inside]
    normalized, unsolved = undistort_newton(pixels[None], [camera_matrix], [np.array(lens)])
    solved = ~unsolved[0]
    assert solved.mean() > 0.99
    np.testing.assert_allclose(normalized[0, solved], truth[solved], atol=1e-10)
