"""Scoring predicted 3D poses and recovered cameras, as ``epipose eval`` reports them.

- :mod:`.scoring`: a :class:`PoseSet` against its truth under the joint protocols and the
  Pose Structure Score; the printed table; a user's own predictions file.
- :mod:`.matching`: which pose is which true person (by directions from the camera, so any
  scale), identity switches, rows that hold over time for a reference without ids.
- :mod:`.extrinsics`: rotation errors per camera pair, camera positions after one similarity.
"""

from .extrinsics import position_report, rotation_report
from .matching import (
    MAX_MATCH_SIZES,
    IdentitySwitches,
    directions,
    identity_rows,
    in_rows,
    match_people,
    rows_by_identity,
)
from .scoring import (
    DEFAULT_PROTOCOLS,
    MIN_POSES_PER_CLUSTER,
    PROTOCOL_NAMES,
    PoseSet,
    PssReference,
    SetEvaluation,
    check_protocols,
    evaluate_pose_set,
    fit_pss_reference,
    format_table,
    load_pss_reference,
    mean_pose_set,
    oracle_mean_pose,
    pose_set_from_file,
    pss_cluster_counts,
    scorable_poses,
)

__all__ = [
    "DEFAULT_PROTOCOLS",
    "MAX_MATCH_SIZES",
    "MIN_POSES_PER_CLUSTER",
    "PROTOCOL_NAMES",
    "IdentitySwitches",
    "PoseSet",
    "PssReference",
    "SetEvaluation",
    "check_protocols",
    "directions",
    "evaluate_pose_set",
    "fit_pss_reference",
    "format_table",
    "identity_rows",
    "in_rows",
    "load_pss_reference",
    "match_people",
    "mean_pose_set",
    "oracle_mean_pose",
    "pose_set_from_file",
    "position_report",
    "pss_cluster_counts",
    "rotation_report",
    "rows_by_identity",
    "scorable_poses",
]
