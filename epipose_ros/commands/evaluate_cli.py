"""The ``epipose eval`` and ``epipose pss fit|stability`` subcommands (parsers and handlers).

:func:`add_evaluation_commands` registers them on the ``epipose`` parser; the handlers import
what they need when they run, and raise ValueError for bad input, which the CLI prints as one
line with a non-zero exit code.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_evaluation_commands"]

# The paper's seed-stability check on Human3.6M, for the printed comparison.
_PAPER_MEAN_IOU = 0.78


def _eval(arguments: argparse.Namespace) -> int:
    from .evaluate import evaluate_prediction_file, evaluate_recording

    protocols = {"protocols": arguments.joints} if arguments.joints else {}
    source = Path(arguments.source)
    if not source.exists():
        raise ValueError(f"{source}: no such file")
    if source.suffix == ".npz":
        if arguments.truth or arguments.camera or arguments.reference_calibration:
            raise ValueError(
                "--truth, --camera and --reference-calibration are for a pipeline output, not "
                "an .npz"
            )
        report = evaluate_prediction_file(
            source, arguments.out, arguments.units, arguments.pss, **protocols
        )
    else:
        if arguments.units:
            raise ValueError("--units is for an .npz of predictions; a bag is in metres")
        report = evaluate_recording(
            source,
            arguments.out,
            arguments.truth,
            arguments.pss,
            arguments.camera,
            arguments.reference_calibration,
            **protocols,
        )
    print(report.text)
    return 0


def _load_poses(path: str):
    """(N, J, 3) poses (key 'poses', else 'gt') and their joint names of an .npz."""
    import numpy as np

    from epipose_core.skeleton import H36M_JOINTS

    if not Path(path).is_file():
        raise ValueError(f"{path}: no such file")
    with np.load(path, allow_pickle=False) as archive:
        key = next((key for key in ("poses", "gt") if key in archive.files), None)
        if key is None:
            raise ValueError(f"{path} has no 'poses' (or 'gt') array; it has {archive.files}")
        poses = archive[key].astype(float)
        names = (
            tuple(str(name) for name in archive["joint_names"])
            if "joint_names" in archive.files
            else H36M_JOINTS
        )
    if poses.ndim != 3 or poses.shape[1:] != (len(names), 3):
        raise ValueError(
            f"{path}: '{key}' must be (N, {len(names)}, 3) poses of the skeleton "
            f"({', '.join(names[:3])}, ...), got {poses.shape}; other skeletons need a "
            "'joint_names' array"
        )
    return poses, names


def _pss_fit(arguments: argparse.Namespace) -> int:
    from epipose_core.evaluation import MIN_POSES_PER_CLUSTER
    from epipose_core.evaluation.pss import PoseStructureScore

    poses, names = _load_poses(arguments.poses)
    out = Path(arguments.out)
    for k in arguments.k:
        score = PoseStructureScore.fit(
            poses, k, arguments.seed, n_init=arguments.n_init, joint_names=names
        )
        path = out if len(arguments.k) == 1 else out.with_name(f"{out.stem}_k{k}{out.suffix}")
        path.parent.mkdir(parents=True, exist_ok=True)
        score.save(path)
        sparse = len(poses) < MIN_POSES_PER_CLUSTER * k
        print(
            f"wrote {path}: k={k} centres of {len(poses)} poses x {len(names)} joints "
            f"(seed {arguments.seed}, n_init {arguments.n_init})"
            + (f"; fewer than {MIN_POSES_PER_CLUSTER} poses per cluster" if sparse else "")
        )
    return 0


def _pss_stability(arguments: argparse.Namespace) -> int:
    from epipose_core.evaluation.pss import cluster_stability

    if arguments.seeds < 2:
        raise ValueError("a stability check compares runs: --seeds must be 2 or more")
    poses, names = _load_poses(arguments.poses)
    seeds = list(range(arguments.seeds))
    print(
        f"PSS seed stability on {len(poses)} poses: k-means with seeds 0..{len(seeds) - 1}, "
        f"n_init {arguments.n_init}, clusters of every pair of runs matched by Hungarian IoU "
        f"(paper, Human3.6M: mean IoU {_PAPER_MEAN_IOU})"
    )
    for k in arguments.k:
        report = cluster_stability(poses, k, seeds, n_init=arguments.n_init, joint_names=names)
        pairs = len(seeds) * (len(seeds) - 1) // 2
        print(
            f"  k={k}: matched cluster IoU mean {report['mean_iou']:.3f}, min "
            f"{report['min_pair_iou']:.3f}, max {report['max_pair_iou']:.3f} over {pairs} pairs"
        )
    return 0


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def add_evaluation_commands(commands) -> None:
    """Add ``eval`` and ``pss`` to the ``epipose`` subparsers ``commands``."""
    evaluate = commands.add_parser(
        "eval",
        help="score a pipeline output (or an .npz of predictions) against ground truth",
        description="Monocular skeletons and pseudo-labels vs ground truth (MPJPE, NMPJPE, "
        "PMPJPE, PCK@150, AUC, mPSS; 17 and 14 joints), recovered vs reference extrinsics; "
        "a table, DIR/eval.json and PNG figures.",
    )
    evaluate.add_argument(
        "source", help="OUT.mcap of epipose pipeline, or an .npz with pred and gt (N, 17, 3)"
    )
    evaluate.add_argument(
        "--truth", help="the input bag, for its ground truth (default: what OUT recorded)"
    )
    evaluate.add_argument("--out", help="folder for eval.json and the figures (OUT_eval/)")
    evaluate.add_argument(
        "--pss", nargs="+", help="PSS centre files of epipose pss fit (default: fit on the truth)"
    )
    evaluate.add_argument("--camera", help="only this camera's skeletons and labels")
    evaluate.add_argument(
        "--reference-calibration",
        metavar="CALIBRATION",
        help="score against OUT's 2D detections (<cam>/pose2d) triangulated through this "
        "calibration of the rig (.qca.txt, .toml, .json, ...; cameras matched by name, else "
        "order) instead of ground truth, and compare the extrinsics with its cameras",
    )
    evaluate.add_argument(
        "--joints",
        nargs="+",
        metavar="PROTOCOL",
        help="joint protocols to score: h36m17, h36m14 (the default: both), limbs12 (the 12 "
        "limb joints BlazePose and H36M share, for real footage); mPSS needs h36m17",
    )
    evaluate.add_argument(
        "--units", choices=["mm", "m"], help="an .npz's units when it has no 'units' key"
    )
    evaluate.set_defaults(handler=_eval)

    pss = commands.add_parser("pss", help="Pose Structure Score: fit centres, check stability")
    verbs = pss.add_subparsers(dest="verb", required=True)
    for verb, handler, text in (
        ("fit", _pss_fit, "fit k-means cluster centres on ground-truth poses"),
        ("stability", _pss_stability, "matched cluster IoU of k-means over several seeds"),
    ):
        parser = verbs.add_parser(verb, help=text)
        parser.add_argument(
            "poses", help="an .npz with 'poses' (or 'gt') (N, J, 3) [and 'joint_names']"
        )
        default_ks = [50, 100] if verb == "fit" else [50]
        parser.add_argument("--k", type=_positive, nargs="+", default=default_ks, help="clusters")
        parser.add_argument("--n-init", type=_positive, default=10, help="k-means restarts")
        parser.set_defaults(handler=handler)
        if verb == "fit":
            parser.add_argument("--seed", type=int, default=0)
            parser.add_argument(
                "--out", required=True, help="centres.npz (several k: centres_k50.npz, ...)"
            )
        else:
            parser.add_argument("--seeds", type=_positive, default=10, help="seeds 0..n-1")
