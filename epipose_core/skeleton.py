"""Skeleton definitions: the canonical H36M 17-joint order and mappings from other detectors.

Every pose array in epipose uses the H36M order below unless a function says otherwise. Other
skeletons reach it through a :class:`JointMapping`, a (17, S) weight matrix: each H36M joint is a
weighted mean of source joints (a single joint, or a midpoint such as the pelvis from both hips).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "H36M_JOINTS",
    "H36M_BONES",
    "H36M_LEFT_RIGHT_PAIRS",
    "H36M_FLIP_PERMUTATION",
    "JointMapping",
    "MPII_JOINTS",
    "COCO_JOINTS",
    "PANOPTIC_JOINTS",
    "BLAZEPOSE_JOINTS",
    "BLAZEPOSE_BODY",
    "BLAZEPOSE_FEET",
    "FROM_MPII",
    "FROM_COCO",
    "FROM_PANOPTIC",
    "FROM_BLAZEPOSE",
    "MAPPINGS",
    "bone_lengths",
    "flip_permutation",
    "height_scale",
    "HUMAN_PROPORTIONS",
    "LIMB_BONES",
    "MIN_KEYPOINT_CONFIDENCE",
    "foot_columns",
]

# A 2D keypoint less sure than this is treated as missing (crops, lifting, labels, matching).
MIN_KEYPOINT_CONFIDENCE = 0.3

H36M_JOINTS: tuple[str, ...] = (
    "hip",
    "right_hip",
    "right_knee",
    "right_foot",
    "left_hip",
    "left_knee",
    "left_foot",
    "spine",
    "thorax",
    "neck_nose",
    "head",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "right_shoulder",
    "right_elbow",
    "right_wrist",
)

# (parent, child) pairs in the kinematic tree rooted at the hip.
H36M_BONES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3),
    (0, 4), (4, 5), (5, 6),
    (0, 7), (7, 8), (8, 9), (9, 10),
    (8, 11), (11, 12), (12, 13),
    (8, 14), (14, 15), (15, 16),
)  # fmt: skip

H36M_LEFT_RIGHT_PAIRS: tuple[tuple[int, int], ...] = (
    (4, 1), (5, 2), (6, 3), (11, 14), (12, 15), (13, 16),
)  # fmt: skip


def flip_permutation(n_joints: int, pairs: tuple[tuple[int, int], ...]) -> tuple[int, ...]:
    """The column order that swaps each (left, right) of ``pairs`` among ``n_joints``."""
    permutation = list(range(n_joints))
    for left, right in pairs:
        permutation[left], permutation[right] = right, left
    return tuple(permutation)


# Index array that swaps left and right joints, for mirrored images.
H36M_FLIP_PERMUTATION = flip_permutation(len(H36M_JOINTS), H36M_LEFT_RIGHT_PAIRS)

MPII_JOINTS: tuple[str, ...] = (
    "right_ankle", "right_knee", "right_hip", "left_hip", "left_knee", "left_ankle",
    "pelvis", "thorax", "upper_neck", "head_top",
    "right_wrist", "right_elbow", "right_shoulder", "left_shoulder", "left_elbow", "left_wrist",
)  # fmt: skip

COCO_JOINTS: tuple[str, ...] = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)  # fmt: skip

# CMU Panoptic "joints19" order (hdPose3d_stage1_coco19).
PANOPTIC_JOINTS: tuple[str, ...] = (
    "neck", "nose", "body_center",
    "left_shoulder", "left_elbow", "left_wrist", "left_hip", "left_knee", "left_ankle",
    "right_shoulder", "right_elbow", "right_wrist", "right_hip", "right_knee", "right_ankle",
    "left_eye", "left_ear", "right_eye", "right_ear",
)  # fmt: skip

# MediaPipe BlazePose 33 landmarks.
BLAZEPOSE_JOINTS: tuple[str, ...] = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer",
    "right_eye_inner", "right_eye", "right_eye_outer", "left_ear", "right_ear",
    "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee",
    "left_ankle", "right_ankle", "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)  # fmt: skip

# The BlazePose landmarks a mediapipe pose2d carries after its 17 H36M joints: 11-32, shoulders
# to toes (the face is left out), and of those the feet's outline.
BLAZEPOSE_BODY: tuple[int, ...] = tuple(range(11, 33))
BLAZEPOSE_FEET = ("left_heel", "right_heel", "left_foot_index", "right_foot_index")


def foot_columns(n_keypoints: int) -> list[int]:
    """The columns of a pose2d with ``n_keypoints`` keypoints that hold BlazePose's heels and
    toes ([] for a layout without feet: 17 H36M joints alone, or 17 + MPII's)."""
    if n_keypoints != len(H36M_JOINTS) + len(BLAZEPOSE_BODY):
        return []
    return [
        len(H36M_JOINTS) + BLAZEPOSE_BODY.index(BLAZEPOSE_JOINTS.index(name))
        for name in BLAZEPOSE_FEET
    ]


@dataclass(frozen=True)
class JointMapping:
    """A linear map from a source skeleton to H36M-17.

    ``weights`` is (17, S); row j holds the weights of the source joints whose mean is H36M joint
    j. A mapped joint is missing (NaN) when any source joint it needs is missing, and its
    confidence is the lowest of theirs.
    """

    source: str
    source_joints: tuple[str, ...]
    weights: np.ndarray

    @classmethod
    def from_recipe(
        cls, source: str, source_joints: tuple[str, ...], recipe: dict[str, tuple[str, ...]]
    ) -> JointMapping:
        """Build a mapping from {h36m joint: source joint names averaged with equal weight}."""
        if set(recipe) != set(H36M_JOINTS):
            missing = sorted(set(H36M_JOINTS) - set(recipe))
            raise ValueError(f"mapping from {source} does not define H36M joints {missing}")
        weights = np.zeros((len(H36M_JOINTS), len(source_joints)))
        for row, joint in enumerate(H36M_JOINTS):
            columns = [source_joints.index(name) for name in recipe[joint]]
            weights[row, columns] = 1.0 / len(columns)
        weights.setflags(write=False)
        return cls(source, source_joints, weights)

    def apply(self, points: np.ndarray, confidence: np.ndarray | None = None):
        """Map source joints to H36M.

        Args:
            points: (*, S, D) source joints, NaN where missing.
            confidence: (*, S) or None.

        Returns:
            (*, 17, D) points, and (*, 17) confidence when ``confidence`` was given.
        """
        points = np.asarray(points, dtype=float)
        n_source = len(self.source_joints)
        if points.ndim < 2 or points.shape[-2] != n_source:
            raise ValueError(
                f"{self.source} mapping expects (*, {n_source}, D) points, got {points.shape}"
            )
        used = self.weights > 0  # (17, S)
        missing = np.isnan(points).any(axis=-1)  # (*, S)
        mapped = np.einsum("js,...sd->...jd", self.weights, np.nan_to_num(points))
        mapped_missing = (missing[..., None, :] & used).any(axis=-1)  # (*, 17)
        mapped[mapped_missing] = np.nan
        if confidence is None:
            return mapped
        confidence = np.asarray(confidence, dtype=float)
        if confidence.shape != points.shape[:-1]:
            raise ValueError(
                f"confidence shape {confidence.shape} does not match points {points.shape[:-1]}"
            )
        masked = np.where(used, confidence[..., None, :], np.inf)  # (*, 17, S)
        mapped_confidence = masked.min(axis=-1)
        mapped_confidence[mapped_missing] = 0.0
        return mapped, mapped_confidence


# The limb joints every source skeleton names as H36M does, H36M's feet being their ankles.
_LIMBS: dict[str, tuple[str, ...]] = {
    "right_hip": ("right_hip",),
    "right_knee": ("right_knee",),
    "right_foot": ("right_ankle",),
    "left_hip": ("left_hip",),
    "left_knee": ("left_knee",),
    "left_foot": ("left_ankle",),
    "left_shoulder": ("left_shoulder",),
    "left_elbow": ("left_elbow",),
    "left_wrist": ("left_wrist",),
    "right_shoulder": ("right_shoulder",),
    "right_elbow": ("right_elbow",),
    "right_wrist": ("right_wrist",),
}

FROM_MPII = JointMapping.from_recipe(
    "mpii",
    MPII_JOINTS,
    {
        **_LIMBS,
        "hip": ("pelvis",),
        "spine": ("pelvis", "thorax"),
        "thorax": ("thorax",),
        "neck_nose": ("upper_neck",),
        "head": ("head_top",),
    },
)

FROM_COCO = JointMapping.from_recipe(
    "coco",
    COCO_JOINTS,
    {
        **_LIMBS,
        "hip": ("left_hip", "right_hip"),
        "spine": ("left_hip", "right_hip", "left_shoulder", "right_shoulder"),
        "thorax": ("left_shoulder", "right_shoulder"),
        "neck_nose": ("nose",),
        # COCO has no head top: the centre of eyes and ears stands in for it.
        "head": ("left_eye", "right_eye", "left_ear", "right_ear"),
    },
)

FROM_PANOPTIC = JointMapping.from_recipe(
    "panoptic",
    PANOPTIC_JOINTS,
    {
        **_LIMBS,
        "hip": ("body_center",),
        "spine": ("body_center", "neck"),
        "thorax": ("neck",),
        "neck_nose": ("nose",),
        "head": ("left_eye", "right_eye", "left_ear", "right_ear"),
    },
)

FROM_BLAZEPOSE = JointMapping.from_recipe(
    "blazepose",
    BLAZEPOSE_JOINTS,
    {
        **_LIMBS,
        "hip": ("left_hip", "right_hip"),
        "spine": ("left_hip", "right_hip", "left_shoulder", "right_shoulder"),
        "thorax": ("left_shoulder", "right_shoulder"),
        "neck_nose": ("nose",),
        "head": ("left_ear", "right_ear"),
    },
)

MAPPINGS: dict[str, JointMapping] = {
    mapping.source: mapping for mapping in (FROM_MPII, FROM_COCO, FROM_PANOPTIC, FROM_BLAZEPOSE)
}


def bone_lengths(points3d: np.ndarray, bones=H36M_BONES) -> np.ndarray:
    """Length of each bone.

    Args:
        points3d: (*, J, 3).
        bones: B (parent, child) joint index pairs.

    Returns:
        (*, B) lengths, NaN where an end is missing.
    """
    points3d = np.asarray(points3d, dtype=float)
    parents = [parent for parent, _ in bones]
    children = [child for _, child in bones]
    return np.linalg.norm(points3d[..., children, :] - points3d[..., parents, :], axis=-1)


# Segment lengths as fractions of stature, from the anthropometric table in Winter,
# "Biomechanics and Motor Control of Human Movement" (4th ed., 2009, fig. 4.1, after Drillis &
# Contini). Used to build synthetic people and to turn a known body height into a scale.
HUMAN_PROPORTIONS: dict[tuple[int, int], float] = {
    (0, 1): 0.0955, (1, 2): 0.245, (2, 3): 0.246,
    (0, 4): 0.0955, (4, 5): 0.245, (5, 6): 0.246,
    (0, 7): 0.144, (7, 8): 0.144, (8, 9): 0.100, (9, 10): 0.080,
    (8, 11): 0.1295, (11, 12): 0.186, (12, 13): 0.146,
    (8, 14): 0.1295, (14, 15): 0.186, (15, 16): 0.146,
}  # fmt: skip

# The long limb bones, whose detected ends are the most reliable for a height-based scale.
LIMB_BONES: tuple[tuple[int, int], ...] = (
    (1, 2), (2, 3), (4, 5), (5, 6), (11, 12), (12, 13), (14, 15), (15, 16),
)  # fmt: skip


def height_scale(points3d: np.ndarray, height: float) -> float:
    """Factor that gives H36M joints the limb lengths of a person ``height`` tall.

    Args:
        points3d: (*, 17, 3) joints in any unit, NaN where missing; each bone's length is the
            median over the poses.
        height: the person's height, in the unit wanted.

    Returns:
        The median over :data:`LIMB_BONES` of ``height * HUMAN_PROPORTIONS[bone] / length``,
        NaN when no limb has a length.
    """
    lengths = bone_lengths(points3d).reshape(-1, len(H36M_BONES))[:, _LIMB_INDEX]
    # one pose (the inference node's case, every frame): its own lengths, without nanmedian's
    # 100 us
    measured = lengths[0] if len(lengths) == 1 else np.nanmedian(lengths, axis=0)
    usable = np.isfinite(measured) & (measured > 0)
    if not usable.any():
        return float("nan")
    return float(np.median(height * _LIMB_PROPORTION[usable] / measured[usable]))


_LIMB_INDEX = np.array([H36M_BONES.index(bone) for bone in LIMB_BONES])
_LIMB_PROPORTION = np.array([HUMAN_PROPORTIONS[bone] for bone in LIMB_BONES])
