"""Skeletons: the H36M order, left/right flips and mappings from other detectors."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.skeleton import (
    BLAZEPOSE_JOINTS,
    COCO_JOINTS,
    FROM_BLAZEPOSE,
    FROM_COCO,
    FROM_MPII,
    FROM_PANOPTIC,
    H36M_BONES,
    H36M_FLIP_PERMUTATION,
    H36M_JOINTS,
    H36M_LEFT_RIGHT_PAIRS,
    HUMAN_PROPORTIONS,
    LIMB_BONES,
    MAPPINGS,
    MPII_JOINTS,
    PANOPTIC_JOINTS,
    JointMapping,
    bone_lengths,
)

# Independent statement of what each H36M joint is built from, per source skeleton: a source
# joint name or a tuple of names whose mean it is.
_COMMON_LIMBS = {
    "right_hip": "right_hip",
    "right_knee": "right_knee",
    "right_foot": "right_ankle",
    "left_hip": "left_hip",
    "left_knee": "left_knee",
    "left_foot": "left_ankle",
    "left_shoulder": "left_shoulder",
    "left_elbow": "left_elbow",
    "left_wrist": "left_wrist",
    "right_shoulder": "right_shoulder",
    "right_elbow": "right_elbow",
    "right_wrist": "right_wrist",
}
EXPECTED = {
    "mpii": {
        **_COMMON_LIMBS,
        "hip": "pelvis",
        "spine": ("pelvis", "thorax"),
        "thorax": "thorax",
        "neck_nose": "upper_neck",
        "head": "head_top",
    },
    "coco": {
        **_COMMON_LIMBS,
        "hip": ("left_hip", "right_hip"),
        "spine": ("left_hip", "right_hip", "left_shoulder", "right_shoulder"),
        "thorax": ("left_shoulder", "right_shoulder"),
        "neck_nose": "nose",
        "head": ("left_eye", "right_eye", "left_ear", "right_ear"),
    },
    "panoptic": {
        **_COMMON_LIMBS,
        "hip": "body_center",
        "spine": ("body_center", "neck"),
        "thorax": "neck",
        "neck_nose": "nose",
        "head": ("left_eye", "right_eye", "left_ear", "right_ear"),
    },
    "blazepose": {
        **_COMMON_LIMBS,
        "hip": ("left_hip", "right_hip"),
        "spine": ("left_hip", "right_hip", "left_shoulder", "right_shoulder"),
        "thorax": ("left_shoulder", "right_shoulder"),
        "neck_nose": "nose",
        "head": ("left_ear", "right_ear"),
    },
}
ALL_MAPPINGS = [FROM_MPII, FROM_COCO, FROM_PANOPTIC, FROM_BLAZEPOSE]
SOURCE_JOINTS = {
    "mpii": MPII_JOINTS,
    "coco": COCO_JOINTS,
    "panoptic": PANOPTIC_JOINTS,
    "blazepose": BLAZEPOSE_JOINTS,
}


def _source_pose(mapping: JointMapping, rng: np.random.Generator, dims: int = 3) -> np.ndarray:
    return rng.normal(size=(len(mapping.source_joints), dims))


def _expected_joint(mapping: JointMapping, pose: np.ndarray, joint: str) -> np.ndarray:
    names = EXPECTED[mapping.source][joint]
    names = (names,) if isinstance(names, str) else names
    return np.mean([pose[mapping.source_joints.index(name)] for name in names], axis=0)


# --- smoke ---------------------------------------------------------------------------------


def test_h36m_has_17_unique_joints_and_a_tree_of_16_bones():
    assert len(H36M_JOINTS) == 17 == len(set(H36M_JOINTS))
    assert len(H36M_BONES) == 16
    children = [child for _, child in H36M_BONES]
    assert sorted(children) == list(range(1, 17))  # every joint but the root has one parent


def test_source_joint_lists_have_their_published_sizes():
    assert (len(MPII_JOINTS), len(COCO_JOINTS)) == (16, 17)
    assert (len(PANOPTIC_JOINTS), len(BLAZEPOSE_JOINTS)) == (19, 33)


def test_mappings_registry_holds_every_mapping_by_source():
    assert MAPPINGS == {
        "blazepose": FROM_BLAZEPOSE,
        "coco": FROM_COCO,
        "mpii": FROM_MPII,
        "panoptic": FROM_PANOPTIC,
    }
    for name, joints in (("blazepose", BLAZEPOSE_JOINTS), ("coco", COCO_JOINTS),
                         ("mpii", MPII_JOINTS), ("panoptic", PANOPTIC_JOINTS)):  # fmt: skip
        assert MAPPINGS[name].source == name and MAPPINGS[name].source_joints == joints


@pytest.mark.parametrize("mapping", ALL_MAPPINGS, ids=lambda m: m.source)
def test_mapping_weights_rows_are_means(mapping):
    assert mapping.weights.shape == (17, len(mapping.source_joints))
    np.testing.assert_allclose(mapping.weights.sum(axis=1), 1.0)
    assert not mapping.weights.flags.writeable


def test_human_proportions_cover_every_bone_and_limbs_are_bones():
    assert set(HUMAN_PROPORTIONS) == set(H36M_BONES)
    assert set(LIMB_BONES) <= set(H36M_BONES)


# --- shapes --------------------------------------------------------------------------------


@pytest.mark.parametrize("mapping", ALL_MAPPINGS, ids=lambda m: m.source)
@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_mapping_output_shapes(mapping, batch, rng):
    n_source = len(mapping.source_joints)
    points = rng.normal(size=batch + (n_source, 2))
    confidence = rng.uniform(size=batch + (n_source,))
    mapped, mapped_confidence = mapping.apply(points, confidence)
    assert mapped.shape == batch + (17, 2)
    assert mapped_confidence.shape == batch + (17,)
    assert mapping.apply(points).shape == batch + (17, 2)


def test_bone_lengths_shape_and_known_value():
    points = np.zeros((2, 17, 3))
    points[:, 1] = [3.0, 4.0, 0.0]  # hip -> right_hip is 5 long
    lengths = bone_lengths(points)
    assert lengths.shape == (2, 16)
    assert lengths[0, H36M_BONES.index((0, 1))] == pytest.approx(5.0)
    assert lengths[0, H36M_BONES.index((1, 2))] == pytest.approx(5.0)


def test_bone_lengths_nan_where_an_end_is_missing():
    points = np.ones((17, 3))
    points[2] = np.nan
    lengths = bone_lengths(points)
    missing = [index for index, bone in enumerate(H36M_BONES) if 2 in bone]
    assert np.isnan(lengths[missing]).all()
    assert np.isfinite(np.delete(lengths, missing)).all()


# --- exceptions ----------------------------------------------------------------------------


@pytest.mark.parametrize("mapping", ALL_MAPPINGS, ids=lambda m: m.source)
def test_mapping_rejects_wrong_joint_count(mapping):
    with pytest.raises(ValueError, match=f"{mapping.source} mapping expects"):
        mapping.apply(np.zeros((len(mapping.source_joints) + 1, 2)))
    with pytest.raises(ValueError, match="mapping expects"):
        mapping.apply(np.zeros(3))


def test_mapping_rejects_confidence_of_wrong_shape():
    with pytest.raises(ValueError, match="confidence shape"):
        FROM_COCO.apply(np.zeros((4, 17, 2)), np.ones((4, 16)))


def test_from_recipe_rejects_a_recipe_missing_joints():
    with pytest.raises(ValueError, match="does not define H36M joints"):
        JointMapping.from_recipe("toy", ("a",), {"hip": ("a",)})


# --- accuracy ------------------------------------------------------------------------------


@pytest.mark.parametrize("mapping", ALL_MAPPINGS, ids=lambda m: m.source)
def test_mapping_gives_the_expected_h36m_joints(mapping, rng):
    pose = _source_pose(mapping, rng)
    mapped = mapping.apply(pose)
    for index, joint in enumerate(H36M_JOINTS):
        np.testing.assert_allclose(
            mapped[index], _expected_joint(mapping, pose, joint), atol=1e-12, err_msg=joint
        )


def test_coco_hip_is_midpoint_of_the_hips_and_thorax_of_the_shoulders():
    pose = np.zeros((17, 2))
    pose[COCO_JOINTS.index("left_hip")] = [10.0, 100.0]
    pose[COCO_JOINTS.index("right_hip")] = [30.0, 104.0]
    pose[COCO_JOINTS.index("left_shoulder")] = [0.0, 50.0]
    pose[COCO_JOINTS.index("right_shoulder")] = [40.0, 54.0]
    mapped = FROM_COCO.apply(pose)
    np.testing.assert_allclose(mapped[H36M_JOINTS.index("hip")], [20.0, 102.0])
    np.testing.assert_allclose(mapped[H36M_JOINTS.index("thorax")], [20.0, 52.0])
    np.testing.assert_allclose(mapped[H36M_JOINTS.index("spine")], [20.0, 77.0])
    np.testing.assert_allclose(mapped[H36M_JOINTS.index("left_hip")], [10.0, 100.0])


def test_mpii_pelvis_becomes_hip_and_head_top_head():
    pose = np.arange(16 * 2, dtype=float).reshape(16, 2)
    mapped = FROM_MPII.apply(pose)
    np.testing.assert_array_equal(
        mapped[H36M_JOINTS.index("hip")], pose[MPII_JOINTS.index("pelvis")]
    )
    np.testing.assert_array_equal(
        mapped[H36M_JOINTS.index("head")], pose[MPII_JOINTS.index("head_top")]
    )
    np.testing.assert_array_equal(
        mapped[H36M_JOINTS.index("right_foot")], pose[MPII_JOINTS.index("right_ankle")]
    )


@pytest.mark.parametrize("mapping", ALL_MAPPINGS, ids=lambda m: m.source)
def test_mapping_propagates_nan_only_to_joints_that_use_the_missing_source(mapping, rng):
    pose = _source_pose(mapping, rng, dims=2)
    missing_source = mapping.source_joints.index("left_hip")
    pose[missing_source, 0] = np.nan  # one coordinate is enough to count as missing
    confidence = rng.uniform(0.5, 1.0, size=len(mapping.source_joints))
    mapped, mapped_confidence = mapping.apply(pose, confidence)
    uses_it = mapping.weights[:, missing_source] > 0
    assert uses_it[H36M_JOINTS.index("left_hip")]
    assert np.isnan(mapped[uses_it]).all()
    assert np.isfinite(mapped[~uses_it]).all()
    assert (mapped_confidence[uses_it] == 0.0).all()
    assert (mapped_confidence[~uses_it] > 0.0).all()


@pytest.mark.parametrize("mapping", ALL_MAPPINGS, ids=lambda m: m.source)
def test_mapped_confidence_is_the_lowest_of_the_sources(mapping, rng):
    pose = _source_pose(mapping, rng, dims=2)
    confidence = rng.uniform(0.0, 1.0, size=(3, len(mapping.source_joints)))
    _, mapped_confidence = mapping.apply(np.broadcast_to(pose, (3,) + pose.shape), confidence)
    for index, joint in enumerate(H36M_JOINTS):
        names = EXPECTED[mapping.source][joint]
        names = (names,) if isinstance(names, str) else names
        columns = [mapping.source_joints.index(name) for name in names]
        np.testing.assert_allclose(mapped_confidence[:, index], confidence[:, columns].min(1))


def test_coco_hip_confidence_is_min_of_both_hips():
    confidence = np.ones(17)
    confidence[COCO_JOINTS.index("left_hip")] = 0.4
    confidence[COCO_JOINTS.index("right_hip")] = 0.7
    _, mapped_confidence = FROM_COCO.apply(np.zeros((17, 2)), confidence)
    assert mapped_confidence[H36M_JOINTS.index("hip")] == pytest.approx(0.4)
    assert mapped_confidence[H36M_JOINTS.index("right_hip")] == pytest.approx(0.7)


# --- left/right flip -----------------------------------------------------------------------


def _mirror_name(name: str) -> str:
    if name.startswith("left_"):
        return "right_" + name[len("left_") :]
    if name.startswith("right_"):
        return "left_" + name[len("right_") :]
    return name


def test_flip_permutation_is_an_involution():
    permutation = np.array(H36M_FLIP_PERMUTATION)
    assert sorted(permutation) == list(range(17))
    np.testing.assert_array_equal(permutation[permutation], np.arange(17))
    assert (permutation != np.arange(17)).sum() == 2 * len(H36M_LEFT_RIGHT_PAIRS)


def test_flip_permutation_swaps_left_and_right_names():
    for index, name in enumerate(H36M_JOINTS):
        assert H36M_JOINTS[H36M_FLIP_PERMUTATION[index]] == _mirror_name(name)


def test_flipping_a_pose_swaps_its_left_and_right_joint_positions(rng):
    pose = rng.normal(size=(4, 17, 3))
    flipped = pose[:, list(H36M_FLIP_PERMUTATION)]
    for left, right in H36M_LEFT_RIGHT_PAIRS:
        np.testing.assert_array_equal(flipped[:, left], pose[:, right])
        np.testing.assert_array_equal(flipped[:, right], pose[:, left])
    for centre in (0, 7, 8, 9, 10):
        np.testing.assert_array_equal(flipped[:, centre], pose[:, centre])
    np.testing.assert_array_equal(flipped[:, list(H36M_FLIP_PERMUTATION)], pose)
