"""Pose metrics (epipose_core.evaluation.metrics) and the Pose Structure Score
(epipose_core.evaluation.pss).

Sections: hand-computed values, independent formulations, joint protocols and reductions,
exceptions, and the Pose Structure Score.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares, minimize_scalar
from scipy.spatial.transform import Rotation

from epipose_core.evaluation.metrics import (
    AUC_THRESHOLDS_MM,
    DEFAULT_CLUSTER_COUNTS,
    H36M_14_JOINTS,
    H36M_17_JOINTS,
    H36M_LIMB_JOINTS,
    PoseStructureScore,
    auc,
    cluster_stability,
    fit_default_scores,
    mpjpe,
    nmpjpe,
    npck,
    pck,
    per_sequence,
    pmpjpe,
    procrustes_align,
)
from epipose_core.evaluation.pss import matched_cluster_iou, normalise_poses
from epipose_core.skeleton import H36M_JOINTS
from epipose_core.synthetic import walking_person


@pytest.fixture(scope="module")
def poses() -> np.ndarray:
    """(900, 17, 3) varied H36M poses in mm, in world coordinates (not root-relative)."""
    return 1000.0 * np.concatenate([walking_person(300, seed=seed) for seed in range(3)])


@pytest.fixture(scope="module")
def structure_score(poses) -> PoseStructureScore:
    return PoseStructureScore.fit(poses, k=20, seed=0, n_init=4)


def _noisy(poses: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    return poses + np.random.default_rng(seed).normal(0.0, sigma, poses.shape)


# --- hand-computed values -------------------------------------------------------------------


def test_a_pose_shifted_by_10_mm_has_mpjpe_10_and_no_error_after_alignment(poses):
    direction = np.array([2.0, -1.0, 2.0]) / 3.0  # a unit vector
    shifted = poses + 10.0 * direction
    assert mpjpe(shifted, poses) == pytest.approx(10.0, abs=1e-9)
    assert mpjpe(shifted, poses, root_joint=0) == pytest.approx(0.0, abs=1e-9)
    assert pmpjpe(shifted, poses) == pytest.approx(0.0, abs=1e-6)
    assert nmpjpe(shifted, poses) == pytest.approx(0.0, abs=1e-6)


def test_mpjpe_of_a_small_case_by_hand():
    gt = np.zeros((2, 2, 3))
    pred = np.array([[[0, 0, 0], [3, 4, 0]], [[0, 0, 6], [0, 8, 0]]], dtype=float)
    assert mpjpe(pred, gt) == pytest.approx((0 + 5 + 6 + 8) / 4)
    np.testing.assert_allclose(mpjpe(pred, gt, reduce="per_pose"), [2.5, 7.0])
    np.testing.assert_allclose(mpjpe(pred, gt, reduce="per_joint"), [3.0, 6.5])
    np.testing.assert_allclose(mpjpe(pred, gt, reduce="none"), [[0, 5], [6, 8]])


def test_a_pose_scaled_by_2_about_any_point_has_nmpjpe_0(poses):
    root = poses[:, :1]
    scaled_about_root = root + 2.0 * (poses - root)
    assert mpjpe(scaled_about_root, poses) > 100.0
    assert nmpjpe(scaled_about_root, poses) == pytest.approx(0.0, abs=1e-6)
    assert nmpjpe(2.0 * poses, poses) == pytest.approx(0.0, abs=1e-6)
    assert npck(scaled_about_root, poses, threshold=1.0) == 100.0
    # Without root centring one scale about the world origin cannot undo a scale about the
    # root, which is why nmpjpe centres by default.
    assert nmpjpe(scaled_about_root, poses, root_joint=None) > 50.0


def test_nmpjpe_of_a_small_case_by_hand():
    gt = np.array([[[0, 0, 0], [100, 0, 0], [0, 100, 0]]], dtype=float)
    pred = np.array([[[0, 0, 0], [50, 0, 0], [0, 0, 50]]], dtype=float)
    # s = <p, q> / <p, p> = 5000 / 5000 = 1, so the errors are 0, 50 and |(0, -100, 50)|.
    expected = (0.0 + 50.0 + np.hypot(100.0, 50.0)) / 3.0
    assert nmpjpe(pred, gt) == pytest.approx(expected)
    # Doubling the prediction halves s and changes nothing else.
    assert nmpjpe(2.0 * pred, gt) == pytest.approx(expected)


def test_a_rotated_scaled_moved_pose_has_pmpjpe_0_but_a_mirrored_one_does_not(poses):
    rotation = Rotation.from_rotvec([0.4, -2.5, 1.0]).as_matrix()
    moved = 0.7 * poses @ rotation.T + np.array([300.0, -20.0, 4000.0])
    assert mpjpe(moved, poses) > 1000.0
    assert pmpjpe(moved, poses) == pytest.approx(0.0, abs=1e-6)
    # A reflection is not a rotation: Procrustes without reflections cannot undo it.
    mirrored = poses * np.array([-1.0, 1.0, 1.0])
    assert pmpjpe(mirrored, poses) > 20.0


def test_pck_and_auc_of_known_errors():
    gt = np.zeros((1, 5, 3))
    errors = np.array([0.0, 100.0, 149.0, 151.0, 200.0])
    pred = gt.copy()
    pred[0, :, 1] = errors
    assert pck(pred, gt) == pytest.approx(60.0)
    assert pck(pred, gt, threshold=100.0) == pytest.approx(40.0)  # within means <=
    np.testing.assert_allclose(pck(pred, gt, reduce="none")[0], [100, 100, 100, 0, 0])
    assert len(AUC_THRESHOLDS_MM) == 31 and AUC_THRESHOLDS_MM[-1] == 150.0
    one_joint = np.array([[[0.0, 12.0, 0.0]]])
    # 12 mm lies within 15, 20, ..., 150: 28 of the 31 thresholds.
    assert auc(one_joint, np.zeros((1, 1, 3))) == pytest.approx(100.0 * 28 / 31)
    assert auc(gt, gt) == 100.0
    # Each joint's share of thresholds: 31, 11, 1, 0, 0 of 31.
    assert auc(pred, gt) == pytest.approx(100.0 * (31 + 11 + 1) / (5 * 31))


# --- independent formulations -----------------------------------------------------------------


def _horn_quaternion_alignment(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Horn (1987): the rotation is the top eigenvector of a 4x4 matrix, never a reflection."""
    source_centred = source - source.mean(axis=0)
    target_centred = target - target.mean(axis=0)
    m = source_centred.T @ target_centred
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = m
    n = np.array(
        [
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
        ]
    )
    _, vectors = np.linalg.eigh(n)
    w, x, y, z = vectors[:, -1]
    rotation = Rotation.from_quat([x, y, z, w]).as_matrix()
    rotated = source_centred @ rotation.T
    scale = (rotated * target_centred).sum() / (source_centred**2).sum()
    return scale * rotated + target.mean(axis=0)


def test_pmpjpe_agrees_with_horns_quaternion_method(poses):
    gt = poses[::30]
    pred = _noisy(gt, 40.0, seed=1) @ Rotation.random(random_state=2).as_matrix().T
    # Mirrored poses, whose best orthogonal map is a reflection, test the sign correction.
    pred[::2] *= np.array([1.0, -1.0, 1.0])
    expected = [
        np.linalg.norm(_horn_quaternion_alignment(p, q) - q, axis=-1).mean()
        for p, q in zip(pred, gt)
    ]
    np.testing.assert_allclose(pmpjpe(pred, gt, reduce="per_pose"), expected, rtol=1e-9)


def test_procrustes_alignment_agrees_with_a_numerical_least_squares_fit(poses):
    gt = poses[:3]
    pred = 1.2 * _noisy(gt, 30.0, seed=4) @ Rotation.from_rotvec([0.3, 0.2, -0.4]).as_matrix()

    def residuals(parameters, source, target):
        rotation = Rotation.from_rotvec(parameters[:3]).as_matrix()
        fitted = np.exp(parameters[3]) * source @ rotation.T + parameters[4:]
        return (fitted - target).ravel()

    aligned = procrustes_align(pred, gt)
    for p, q, ours in zip(pred, gt, aligned):
        fit = least_squares(residuals, np.zeros(7), args=(p, q), xtol=1e-14, ftol=1e-14)
        np.testing.assert_allclose(ours, q + fit.fun.reshape(q.shape), atol=1e-4)


def test_nmpjpe_agrees_with_a_numerical_scale_fit(poses):
    gt = poses[::45]
    pred = 0.6 * _noisy(gt, 50.0, seed=5)
    expected = []
    for p, q in zip(pred, gt):
        p, q = p - p[0], q - q[0]
        best = minimize_scalar(lambda s, p=p, q=q: ((s * p - q) ** 2).sum(), bracket=(0.1, 5))
        expected.append(np.linalg.norm(best.x * p - q, axis=-1).mean())
    np.testing.assert_allclose(nmpjpe(pred, gt, reduce="per_pose"), expected, rtol=1e-6)


def test_mpjpe_and_pck_agree_with_a_joint_by_joint_loop(poses):
    gt = poses[:20]
    pred = _noisy(gt, 90.0, seed=6)
    distances = [
        [float(np.sqrt(((p - q) ** 2).sum())) for p, q in zip(a, b)] for a, b in zip(pred, gt)
    ]
    distances = np.array(distances)
    assert mpjpe(pred, gt) == pytest.approx(distances.mean())
    assert pck(pred, gt, threshold=120.0) == pytest.approx(100.0 * (distances <= 120.0).mean())


# --- joint protocols, masks and reductions ----------------------------------------------------


def test_the_14_joint_protocol_drops_pelvis_spine_and_nose():
    names = {H36M_JOINTS[index] for index in H36M_14_JOINTS}
    assert names == set(H36M_JOINTS) - {"hip", "spine", "neck_nose"}
    assert len(H36M_14_JOINTS) == 14 and H36M_17_JOINTS == tuple(range(17))


def test_the_limb_protocol_is_the_12_joints_blazepose_detects_as_themselves():
    assert H36M_LIMB_JOINTS == (1, 2, 3, 4, 5, 6, 11, 12, 13, 14, 15, 16)
    names = {H36M_JOINTS[index] for index in H36M_LIMB_JOINTS}
    assert names == set(H36M_JOINTS) - {"hip", "spine", "thorax", "neck_nose", "head"}


def test_the_limb_protocol_ignores_the_made_up_joints(poses):
    gt = poses[:10]
    pred = _noisy(gt, 15.0, seed=3)
    pred[:, [0, 7, 8, 9, 10]] += 300.0  # pelvis, spine, thorax, nose, head: not limbs
    assert pmpjpe(pred, gt, joints="limbs12") == pytest.approx(
        pmpjpe(pred[:, H36M_LIMB_JOINTS], gt[:, H36M_LIMB_JOINTS])
    )
    assert pmpjpe(pred, gt, joints="limbs12") < 0.2 * pmpjpe(pred, gt, joints="h36m14")


def test_errors_on_joints_outside_a_protocol_do_not_count(poses):
    gt = poses[:10]
    pred = gt.copy()
    pred[:, [0, 7, 9]] += 40.0
    assert mpjpe(pred, gt, joints="h36m14") == pytest.approx(0.0)
    assert mpjpe(pred, gt, joints="h36m17") == pytest.approx(40.0 * np.sqrt(3) * 3 / 17)
    assert mpjpe(pred, gt, joints="h36m14", reduce="per_joint").shape == (14,)
    # The 14 joints have no pelvis, yet root_joint=0 still centres on it.
    assert mpjpe(pred, gt, joints="h36m14", root_joint=0) == pytest.approx(40.0 * np.sqrt(3))


def test_masked_joints_may_hold_nan_and_are_left_out(poses):
    gt = poses[:8].copy()
    pred = _noisy(gt, 20.0, seed=7)
    valid = np.ones(gt.shape[:2], dtype=bool)
    valid[2, 5] = valid[6, [3, 12]] = False
    gt[2, 5] = pred[6, 12] = np.nan
    errors = np.linalg.norm(pred - gt, axis=-1)
    assert mpjpe(pred, gt, valid=valid) == pytest.approx(errors[valid].mean())
    per_joint = mpjpe(pred, gt, valid=valid, reduce="none")
    assert np.isnan(per_joint[2, 5]) and np.isnan(per_joint[6, 12])
    assert np.isfinite(pmpjpe(pred, gt, valid=valid))


def test_per_sequence_gives_each_sequences_mean(poses):
    gt = poses[:60]
    pred = _noisy(gt, 30.0, seed=8)
    labels = np.repeat(["walk", "squat", "wave"], 20)
    results = per_sequence(pmpjpe, pred, gt, labels, joints="h36m14")
    assert list(results) == ["walk", "squat", "wave"]
    assert results["squat"] == pytest.approx(pmpjpe(pred[20:40], gt[20:40], joints="h36m14"))


# --- exceptions -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("pred_shape", "gt_shape", "message"),
    [
        ((4, 17, 2), (4, 17, 2), r"\(N, J, 3\)"),
        ((17, 3), (17, 3), r"\(N, J, 3\)"),
        ((4, 16, 3), (4, 17, 3), "16 joints but gt has 17"),
        ((4, 17, 3), (5, 17, 3), "4 poses but gt holds 5"),
        ((0, 17, 3), (0, 17, 3), "empty"),
    ],
)
def test_shapes_that_disagree_are_refused(pred_shape, gt_shape, message):
    for metric in (mpjpe, nmpjpe, pmpjpe, pck, npck, auc):
        with pytest.raises(ValueError, match=message):
            metric(np.zeros(pred_shape), np.ones(gt_shape))


def test_nan_without_a_mask_is_refused(poses):
    pred = poses[:4].copy()
    pred[1, 3, 2] = np.nan
    for metric in (mpjpe, nmpjpe, pmpjpe, pck, npck, auc):
        with pytest.raises(ValueError, match=r"pred holds NaN .*pose 1, joint 3.*valid=False"):
            metric(pred, poses[:4])


def test_bad_options_are_refused(poses):
    gt = poses[:4]
    with pytest.raises(ValueError, match="selects from the 17 H36M joints"):
        mpjpe(gt[:, :16], gt[:, :16], joints="h36m14")
    with pytest.raises(ValueError, match="unknown joint protocol"):
        mpjpe(gt, gt, joints="lsp")
    with pytest.raises(ValueError, match="reduce must be"):
        mpjpe(gt, gt, reduce="median")
    with pytest.raises(ValueError, match=r"valid must be a \(4, 17\) bool mask"):
        mpjpe(gt, gt, valid=np.ones((4, 16), dtype=bool))
    few = np.zeros((4, 17), dtype=bool)
    few[:, :2] = True
    with pytest.raises(ValueError, match="at least 3 scored joints"):
        pmpjpe(gt, gt, valid=few)
    no_root = np.ones((4, 17), dtype=bool)
    no_root[2, 0] = False
    with pytest.raises(ValueError, match="root joint 0 is left out in pose 2"):
        nmpjpe(gt, gt, valid=no_root)
    with pytest.raises(ValueError, match="valid is all False"):
        mpjpe(gt, gt, valid=np.zeros((4, 17), dtype=bool))
    with pytest.raises(ValueError, match="threshold"):
        pck(gt, gt, threshold=-1.0)


# --- Pose Structure Score -------------------------------------------------------------------


def test_ground_truth_against_itself_scores_100_at_any_scale(poses, structure_score):
    assert structure_score.score(poses, poses) == 100.0
    assert structure_score.score(2.5 * poses, poses) == 100.0  # PSS is scale invariant


def test_more_joint_noise_lowers_mpss_monotonically(poses, structure_score):
    sigmas = (0.0, 25.0, 75.0, 150.0, 300.0)
    scores = [
        np.mean([structure_score.score(_noisy(poses, sigma, seed), poses) for seed in range(3)])
        for sigma in sigmas
    ]
    assert scores[0] == 100.0
    assert all(np.diff(scores) < -1.0), scores
    assert scores[-1] < 70.0, scores


def test_fitting_records_its_settings_and_is_reproducible(poses, structure_score):
    settings = structure_score.settings()
    assert settings["k"] == 20 and settings["seed"] == 0 and settings["n_init"] == 4
    assert settings["joint_names"] == list(H36M_JOINTS) and settings["n_joints"] == 17
    assert settings["n_reference_poses"] == len(poses) and settings["sklearn_version"]
    again = PoseStructureScore.fit(poses, k=20, seed=0, n_init=4)
    np.testing.assert_array_equal(again.centres, structure_score.centres)
    # The centres live in the normalised space, where each pose is a unit vector.
    assert np.linalg.norm(normalise_poses(poses[:5]), axis=1) == pytest.approx(1.0)


def test_save_and_load_give_identical_scores(tmp_path, poses, structure_score):
    path = tmp_path / "pss_k20.npz"
    structure_score.save(path)
    loaded = PoseStructureScore.load(path, joint_names=H36M_JOINTS)
    assert loaded.settings() == structure_score.settings()
    pred = _noisy(poses, 80.0, seed=9)
    np.testing.assert_array_equal(
        loaded.score(pred, poses, reduce="per_pose"),
        structure_score.score(pred, poses, reduce="per_pose"),
    )


def test_centres_of_another_skeleton_are_refused(tmp_path, poses):
    sixteen = tuple(name for name in H36M_JOINTS if name != "neck_nose")
    other = PoseStructureScore.fit(np.delete(poses, 9, axis=1), k=5, n_init=1, joint_names=sixteen)
    path = tmp_path / "pss_16.npz"
    other.save(path)
    with pytest.raises(ValueError, match="fitted on the skeleton"):
        PoseStructureScore.load(path, joint_names=H36M_JOINTS)
    loaded = PoseStructureScore.load(path)
    with pytest.raises(ValueError, match="17 joints but these cluster centres were fitted on 16"):
        loaded.score(poses, poses)
    with pytest.raises(ValueError, match="fitted on the skeleton"):
        loaded.score(poses[:, :16], poses[:, :16], joint_names=H36M_JOINTS[:16])


def test_a_file_of_another_kind_is_refused(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, weights=np.zeros(3))
    with pytest.raises(ValueError, match="not a Pose Structure Score file"):
        PoseStructureScore.load(path)


def test_pss_refuses_incomplete_or_mismatched_poses(poses, structure_score):
    holed = poses[:10].copy()
    holed[4, 2, 0] = np.nan
    with pytest.raises(ValueError, match="complete poses"):
        structure_score.score(holed, poses[:10])
    with pytest.raises(ValueError, match="same shape"):
        structure_score.score(poses[:10], poses[:11])
    with pytest.raises(ValueError, match="k=50 clusters"):
        PoseStructureScore.fit(poses[:30], k=50)
    with pytest.raises(ValueError, match="joint_names lists 17"):
        PoseStructureScore.fit(poses[:, :16], k=5)


def test_matched_cluster_iou_of_a_small_case_by_hand():
    # A = {0,1}, {2,3}; B = {0,1,2}, {3}: the best matching pairs IoUs 2/3 and 1/2.
    assert matched_cluster_iou([0, 0, 1, 1], [0, 0, 0, 1], 2) == pytest.approx(7 / 12)
    # A = {0,1,2}, {3}; B = {0}, {1,2,3}: both A clusters overlap B1 most, but one to one the
    # best total is A0-B0 and A1-B1, 1/3 each.
    assert matched_cluster_iou([0, 0, 0, 1], [0, 1, 1, 1], 2) == pytest.approx(1 / 3)
    labels = np.random.default_rng(0).integers(0, 6, 200)
    renamed = np.array([3, 5, 0, 1, 4, 2])[labels]
    assert matched_cluster_iou(labels, renamed, 6) == pytest.approx(1.0)


def test_cluster_stability_reports_iou_and_mpss_spread(poses):
    subset = poses[::3]
    report = cluster_stability(
        subset, 8, seeds=(0, 1, 2), pred=_noisy(subset, 60.0, seed=10), n_init=2
    )
    assert report["seeds"] == [0, 1, 2] and len(report["mpss"]) == 3
    assert 0.0 < report["min_pair_iou"] <= report["mean_iou"] <= report["max_pair_iou"] <= 1.0
    assert report["mpss_spread"] == pytest.approx(max(report["mpss"]) - min(report["mpss"]))
    assert [run.seed for run in report["runs"]] == [0, 1, 2]
    with pytest.raises(ValueError, match="at least two seeds"):
        cluster_stability(subset, 8, seeds=(0,))


def test_fit_default_scores_fits_k_50_and_100(poses):
    scores = fit_default_scores(poses[::2], n_init=1)
    assert DEFAULT_CLUSTER_COUNTS == (50, 100)
    assert {k: score.k for k, score in scores.items()} == {50: 50, 100: 100}
