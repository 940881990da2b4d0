"""Several people in view and cameras whose clocks disagree (issue 12), end to end.

    .venv/bin/python bench/bench_people.py                     # every scene below
    .venv/bin/python bench/bench_people.py --scenes synthetic  # the synthetic ones only

Every scene runs ``epipose pipeline --no-learn`` (detector, calibration node, recorder over
DDS) and is scored with ``epipose eval``'s code or against Qualisys:

- ``crowd``: synthetic, 3 people on crossing paths, 5 cameras, 300 frames (ground_truth
  detector, 1 px noise), beside the same rig with 1 person: extrinsics, label PMPJPE, identity
  switches.
- ``offsets``: synthetic, 4 cameras at 30 fps whose clocks are off by 0, +17, -33, +50 ms,
  beside the same bag synchronised: each offset recovered, extrinsics and labels.
- ``multi``: Pose2Sim's real Demo_MultiPerson (4 cameras, 2 people, mediapipe, the lifter
  trained and run on held-out cam04): extrinsics vs the Qualisys calibration, both people
  labelled in the frames where two cameras see both, and every person's labels and held-out
  skeletons scored against the detections triangulated through Qualisys.
- ``shifted``: Pose2Sim's real Demo_SinglePerson, synchronised and with one camera's stamps
  moved (``--shifts cam02:33.3 cam03:-25 ...``, one run each; default cam02 +33 ms): each
  offset recovered, extrinsics vs Qualisys.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from pose2sim_demo import (  # noqa: E402
    DEMO_NAMES,
    POSE2SIM_VERSION,
    demo_folder,
    from_videos_arguments,
    pose2sim_demo,
)

EPIPOSE = Path(sys.executable).parent / "epipose"
OFFSETS_MS = (0.0, 17.0, -33.0, 50.0)
SHIFTED_CAMERA, SHIFT_MS = "cam02", 33.0


class SceneError(RuntimeError):
    """An epipose command of a scene failed; the message is its last error line."""


def _epipose(*arguments: str) -> float:
    started = time.perf_counter()
    run = subprocess.run([str(EPIPOSE), *arguments], capture_output=True, text=True)
    if run.returncode != 0:
        errors = [line for line in run.stderr.splitlines() if "error" in line.lower()]
        print(f"epipose {' '.join(arguments)} failed:\n{run.stdout}\n{run.stderr}")
        raise SceneError(errors[-1] if errors else f"exit {run.returncode}")
    return time.perf_counter() - started


def _pipeline(bag: Path, out: Path, detector: str, learn: bool = False, **extra: str) -> dict:
    """Run the pipeline (no learning unless ``learn``); its calibration file and wall time."""
    calibration = out.with_suffix(".json")
    options = [f"--{key.replace('_', '-')}={value}" for key, value in extra.items()]
    options += [] if learn else ["--no-learn"]
    seconds = _epipose("pipeline", str(bag), "--out", str(out), "--detector", detector,
                       "--calibration-out", str(calibration), *options)  # fmt: skip
    document = json.loads(calibration.read_text())
    offsets = {c["name"]: 1e3 * c.get("time_offset_s", 0.0) for c in document["cameras"]}
    return {"seconds": seconds, "offsets_ms": offsets, "calibration": calibration}


def _scored(out: Path) -> dict:
    from epipose_ros.commands.evaluate import evaluate_recording

    report = evaluate_recording(out, out_dir=out.with_name(out.stem + "_eval"),
                                require_skeletons=False)  # fmt: skip
    labels = report.numbers["sets"]["labels"]
    return {
        "extrinsics_median_deg": report.numbers["extrinsics"]["median_deg"],
        "extrinsics_max_deg": report.numbers["extrinsics"]["max_deg"],
        "labels_pmpjpe_mm": labels["protocols"]["h36m17"]["pmpjpe_mm"],
        "labels_scored": labels["scored_poses"],
        "identity_switches": labels.get("identity_switches"),
        "note": labels["note"],
    }


def crowd(folder: Path) -> dict:
    results = {}
    for people in (3, 1):
        bag = folder / f"crowd{people}.mcap"
        _epipose("bag", "synth", "--out", str(bag), "--cameras", "5", "--frames", "300",
                 "--people", str(people), "--seed", "0")  # fmt: skip
        run = _pipeline(bag, folder / f"crowd{people}_out.mcap", "ground_truth", noise="1.0")
        results[f"{people}_people"] = {**_scored(folder / f"crowd{people}_out.mcap"),
                                       "seconds": round(run["seconds"], 1)}  # fmt: skip
    ratio = results["3_people"]["labels_pmpjpe_mm"] / results["1_people"]["labels_pmpjpe_mm"]
    results["labels_ratio_3_to_1"] = ratio
    return results


def offsets(folder: Path) -> dict:
    from epipose_ros.commands.make_bags import reference_time_offsets

    results = {}
    for name, given in (("synchronised", None), ("offset", OFFSETS_MS)):
        bag = folder / f"{name}.mcap"
        extra = [] if given is None else ["--time-offsets=" + ",".join(f"{v:g}" for v in given)]
        _epipose("bag", "synth", "--out", str(bag), "--cameras", "4", "--frames", "150",
                 "--seed", "0", *extra)  # fmt: skip
        run = _pipeline(bag, folder / f"{name}_out.mcap", "ground_truth", noise="1.0")
        results[name] = {**_scored(folder / f"{name}_out.mcap"),
                         "offsets_ms": run["offsets_ms"]}  # fmt: skip
        if given is not None:
            true = {camera: 1e3 * value for camera, value in reference_time_offsets(bag).items()}
            true = {camera: value - true["cam0"] for camera, value in true.items()}
            results[name]["true_offsets_ms"] = true
            results[name]["offset_errors_ms"] = {
                camera: run["offsets_ms"][camera] - value for camera, value in true.items()
            }
    for key in ("extrinsics_median_deg", "labels_pmpjpe_mm"):
        results[f"{key}_ratio"] = results["offset"][key] / results["synchronised"][key]
    return results


def _bag_from_videos(demo: Path, bag: Path) -> Path:
    _epipose(*from_videos_arguments(demo, bag))
    return demo / "calibration" / "Calib.qca.txt"


def _against_qualisys(calibration: Path, qualisys: Path) -> dict:
    from epipose_core.cameras.calibration_files import load_calibration
    from epipose_core.evaluation import rotation_report

    estimated = {camera.name: camera for camera in load_calibration(calibration)}
    reference = {camera.name: camera for camera in load_calibration(qualisys)}
    names = [name for name in DEMO_NAMES if name in estimated]
    report = rotation_report([estimated[n] for n in names], [reference[n] for n in names])
    return {"median_deg": report["median_deg"], "max_deg": report["max_deg"]}


def _coverage(out: Path) -> dict:
    """Both people labelled in the frames where at least two cameras see two people."""
    from epipose_ros import conversions
    from epipose_ros.bag import BagReader

    seen: dict[int, int] = {}  # camera-0 stamp -> cameras with two people (the rig is synced)
    labelled: dict[int, int] = {}
    for item in BagReader(out).messages(strict=False):
        topic = item.topic
        if topic.endswith("/pose2d"):
            rows = len(conversions.read_pose2d(item.message).points)
            stamp = conversions.stamp_to_ns(item.message.header.stamp)
            seen[stamp] = seen.get(stamp, 0) + (rows >= 2)
        elif topic == f"/{DEMO_NAMES[0]}/pose3d_label":
            rows = len(conversions.read_pose3d(item.message).points)
            labelled[conversions.stamp_to_ns(item.message.header.stamp)] = rows
    frames = [stamp for stamp, cameras in seen.items() if cameras >= 2]
    both = [stamp for stamp in frames if labelled.get(stamp, 0) >= 2]
    return {"frames_two_cameras_see_both": len(frames), "frames_both_labelled": len(both),
            "share": len(both) / max(len(frames), 1)}  # fmt: skip


def multi(folder: Path) -> dict | None:
    demo = demo_folder("MultiPerson")
    if demo is None:
        return None
    bag = folder / "multi.mcap"
    qualisys = _bag_from_videos(demo, bag)
    out = folder / "multi_out.mcap"
    run = _pipeline(bag, out, "mediapipe", learn=True)  # the lifter infers on held-out cam04
    return {**_against_qualisys(run["calibration"], qualisys), **_coverage(out),
            "against_qualisys": _people_scored(out, qualisys), "offsets_ms": run["offsets_ms"],
            "seconds": round(run["seconds"], 1)}  # fmt: skip


def _people_scored(out: Path, qualisys: Path) -> dict:
    """Labels and held-out skeletons of every person against the detections triangulated
    through Qualisys (``epipose eval --reference-calibration``, the 12 limb joints)."""
    from epipose_ros.commands.evaluate import evaluate_recording

    report = evaluate_recording(out, out_dir=out.with_name(out.stem + "_eval"),
                                reference_calibration=qualisys, protocols=["limbs12"])  # fmt: skip
    reference = report.numbers["settings"]["reference"]
    scored = {"reference": {key: reference[key] for key in
                            ("people", "frames", "reprojection_median_px")}}  # fmt: skip
    for name, numbers in report.numbers["sets"].items():
        limbs = numbers["protocols"]["limbs12"]
        scored[name] = {"poses": numbers["scored_poses"], "pmpjpe_mm": limbs["pmpjpe_mm"],
                        "nmpjpe_mm": limbs["nmpjpe_mm"],
                        "identity_switches": numbers.get("identity_switches")}  # fmt: skip
    return scored


def _shift_camera(source: Path, target: Path, camera: str, shift_ns: int) -> None:
    """A copy of the bag in which every message of ``camera`` is stamped ``shift_ns`` later."""
    from epipose_ros import conversions
    from epipose_ros.bag import BagReader, BagWriter

    reader = BagReader(source)
    topics = reader.topics()
    qos = {topic.name: topic.qos_profiles for topic in topics}
    items = []
    for item in reader.messages():
        log_time = item.log_time_ns
        if item.topic.startswith(f"/{camera}/") and hasattr(item.message, "header"):
            stamp = conversions.stamp_to_ns(item.message.header.stamp) + shift_ns
            item.message.header.stamp = conversions.ns_to_stamp(stamp)
            log_time += shift_ns
        items.append((log_time, item))
    with BagWriter(target) as writer:
        # the topics in the source's order: a camera moved earlier stays where the rig lists
        # it instead of becoming camera 0 (a live rig's order is its 'cameras' parameter)
        for topic in topics:
            writer.add_topic(topic.name, topic.type_name, topic.qos_profiles or None)
        for log_time, item in sorted(items, key=lambda entry: entry[0]):
            writer.write(item.topic, item.message, log_time, qos=qos[item.topic] or None)


def shifted(folder: Path, shifts: list[tuple[str, float]] | None = None) -> dict | None:
    """Demo_SinglePerson synchronised, then once per (camera, ms) of ``shifts`` with that
    camera's clock moved: each offset recovered and the extrinsics vs Qualisys."""
    demo = pose2sim_demo()
    if demo is None:
        return None
    bag = folder / "single.mcap"
    qualisys = _bag_from_videos(demo, bag)
    runs = [("synchronised", bag, None, 0.0)]
    for camera, shift_ms in shifts or [(SHIFTED_CAMERA, SHIFT_MS)]:
        moved = folder / f"single_{camera}_{shift_ms:+g}ms.mcap"
        _shift_camera(bag, moved, camera, round(shift_ms * 1e6))
        runs.append((f"{camera} {shift_ms:+g} ms", moved, camera, shift_ms))
    results = {}
    for name, source, camera, shift_ms in runs:
        run = _pipeline(source, folder / f"{source.stem}_out.mcap", "mediapipe")
        results[name] = {**_against_qualisys(run["calibration"], qualisys),
                         "offsets_ms": run["offsets_ms"]}  # fmt: skip
        if camera is not None:  # against cam01: a camera moved earlier becomes camera 0
            found = run["offsets_ms"]
            errors = {other: found[other] - found[DEMO_NAMES[0]] - (shift_ms if other == camera
                                                                     else 0.0)
                      for other in DEMO_NAMES[1:]}  # fmt: skip
            results[name]["offset_error_ms"] = errors[camera]
            results[name]["worst_offset_error_ms"] = max(errors.values(), key=abs)
        print(f"  {name}: {json.dumps(results[name])}", flush=True)
    return results


def _shift(text: str) -> tuple[str, float]:
    camera, _, milliseconds = text.partition(":")
    if camera not in DEMO_NAMES or not milliseconds:
        raise argparse.ArgumentTypeError(f"CAMERA:MS with a camera of {DEMO_NAMES}, got {text}")
    return camera, float(milliseconds)


SCENES = {"crowd": crowd, "offsets": offsets, "multi": multi, "shifted": shifted}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", default=list(SCENES),
                        choices=[*SCENES, "synthetic", "real"])  # fmt: skip
    parser.add_argument("--out", default=None, help="folder for the bags (default: a temp one)")
    parser.add_argument(
        "--shifts", nargs="+", type=_shift, default=None, metavar="CAMERA:MS",
        help="shifted: the clocks to move, one run each (default cam02:33)",
    )  # fmt: skip
    arguments = parser.parse_args()
    groups = {"synthetic": ["crowd", "offsets"], "real": ["multi", "shifted"]}
    scenes = [s for name in arguments.scenes for s in groups.get(name, [name])]
    os.environ.setdefault("ROS_DOMAIN_ID", str(60 + os.getpid() % 40))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    folder = Path(arguments.out or tempfile.mkdtemp(prefix="bench_people_"))
    folder.mkdir(parents=True, exist_ok=True)
    results = {}
    for name in scenes:
        started = time.perf_counter()
        try:
            found = (shifted(folder, arguments.shifts) if name == "shifted"
                     else SCENES[name](folder))  # fmt: skip
        except SceneError as failure:  # measured too: the next scenes still run
            found = {"failed": str(failure)}
        if found is None:
            print(f"{name}: skipped, no Pose2Sim footage (pip download --no-deps "
                  f"pose2sim=={POSE2SIM_VERSION} needs PyPI)")  # fmt: skip
            continue
        results[name] = found
        print(f"{name} ({time.perf_counter() - started:.0f} s):")
        print(json.dumps(found, indent=2, default=str))
    (folder / "bench_people.json").write_text(json.dumps(results, indent=2, default=str))
    print(f"wrote {folder / 'bench_people.json'}")


if __name__ == "__main__":
    main()
