"""Load benchmark of the ROS nodes over real DDS: synchronisation and triangulation of many
cameras at 30 Hz, and the detector's frames per second on 1080x1920 footage.

    .venv/bin/python bench/bench_load.py                       # both sections, print the block
    .venv/bin/python bench/bench_load.py --section load --seconds 60
    .venv/bin/python bench/bench_load.py --section load --executor both  # + EventsExecutor
    .venv/bin/python bench/bench_load.py --section load --profile   # py-spy the node as well
    .venv/bin/python bench/bench_load.py --write-readme        # and into docs/benchmarks.md

Sections:
  load      the calibration node in its own process (``python -m epipose_ros.nodes.calibration``)
            with known extrinsics of a synthetic ring of 16, then 4, cameras. This process
            publishes every camera's ``pose2d`` at 30 Hz: stamp = wall clock at the frame
            instant +-2 ms of per-camera jitter; *spread* arrival publishes each pose at its
            stamp plus 0-1 ms (so the order within a frame is not the stamps'), *burst* (16
            cameras only) publishes a frame's poses all at once, shuffled, once its latest stamp
            has passed. A third process records every ``<cam>/pose3d_label`` (raw CDR, so that
            it takes little CPU) and ``/diagnostics``; it is a process of its own so that
            neither its callbacks nor the publisher's timing share a GIL. A label's latency is
            its DDS source timestamp (the node's publish call) minus its header stamp (the
            pose's): the recorder's scheduling does not enter; its reception time is reported
            next to it. The first 3 s are warm-up and left out. A frame whose set gave no label
            counts as dropped. CPU: per process (the node's per thread too) and the machine's.
  detector  BlazePose (mediapipe) on Pose2Sim's Demo_SinglePerson videos (4 cameras, 1080x1920
            and 1088x1920 portrait): bare ``MediapipeDetector.detect`` per stream, then the
            detector node in its own process fed all 4 streams over DDS (reliable, at most
            ``WINDOW`` images per camera unanswered, so that nothing is dropped): raw images
            over Fast DDS's default and LARGE_DATA transports, and JPEG.

Every process gets ROS_DOMAIN_ID from this process's id and discovery on localhost; the nodes run
in a namespace of their own, so that other runs on the machine are not heard. Edits
docs/benchmarks.md only with ``--write-readme`` (between ``<!-- bench:load:start/end -->``).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")
if os.environ.get("EPIPOSE_BENCH_CHILD") != "1":  # children keep their parent's domain
    os.environ["ROS_DOMAIN_ID"] = str(os.getpid() % 100 + 1)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, PointCloud2  # noqa: E402

from epipose_core.cameras.calibration_files import save_calibration  # noqa: E402
from epipose_core.synthetic import make_scene, observe  # noqa: E402
from epipose_core.synthetic.crowd import walking_people  # noqa: E402
from epipose_ros import conversions  # noqa: E402
from epipose_ros.topic_qos import RESULT_QOS  # noqa: E402

VIDEOS = ROOT / "bench" / ".cache" / "Pose2Sim" / "Demo_SinglePerson" / "videos"
RATE_HZ = 30.0
JITTER_NS = 2_000_000
ARRIVAL_SPREAD_NS = 1_000_000
WARMUP_S = 3.0
GRACE_S = 2.5  # after the last frame: the tail of labels and one more /diagnostics
TARGET_DROPPED_PERCENT = 0.1
TARGET_P99_MS = 20.0  # one person (the load issue)
TARGET_P99_PEOPLE_MS = 25.0  # several people: association and one label each (issue 12)
WINDOW = 2  # detector section: images per camera published and not yet answered
DETECTOR_WARMUP_FRAMES = 5
CLOCK_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
# A serialised message: 4 bytes of CDR encapsulation, then header.stamp (int32 sec, uint32 ns).
_CDR_STAMP = struct.Struct("<iI")


# ---------------------------------------------------------------- processes and CPU


def _child_environment() -> dict[str, str]:
    environment = dict(os.environ, EPIPOSE_BENCH_CHILD="1", PYTHONUNBUFFERED="1")
    environment["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT)] + ([environment["PYTHONPATH"]] if environment.get("PYTHONPATH") else [])
    )
    return environment


def _cpu_seconds(pid: int | None = None) -> float:
    """User + system CPU time of a process (all its threads)."""
    fields = Path(f"/proc/{pid or 'self'}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) * CLOCK_TICK_S


def _thread_cpu_seconds(pid: int) -> dict[str, float]:
    """CPU time per thread name of a process (Fast DDS names its threads)."""
    seconds: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            text = (task / "stat").read_text()
        except OSError:
            continue  # the thread ended
        name = text[text.index("(") + 1 : text.rindex(")")]
        name = re.sub(r"[0-9]+$", "#", name)  # "dds.udp.7412" and "dds.udp.7413" are one kind
        fields = text.rsplit(")", 1)[1].split()
        seconds[name] = seconds.get(name, 0.0) + (int(fields[11]) + int(fields[12])) * CLOCK_TICK_S
    return seconds


def _machine_ticks() -> tuple[int, int]:
    """(busy, total) jiffies of the whole machine since boot."""
    values = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = values[3] + values[4]
    return sum(values) - idle, sum(values)


class _CpuWindow:
    """CPU use of some processes and of the machine between ``start`` and ``stop``."""

    def __init__(self, pids: dict[str, int | None]):
        self.pids = pids

    def start(self) -> None:
        self._wall = time.monotonic()
        self._cpu = {name: _cpu_seconds(pid) for name, pid in self.pids.items()}
        self._machine = _machine_ticks()
        self._threads = _thread_cpu_seconds(self.pids["node"])
        self.load_start = os.getloadavg()

    def stop(self) -> dict[str, object]:
        wall = time.monotonic() - self._wall
        busy, total = _machine_ticks()
        result: dict[str, object] = {
            f"cpu_{name}_percent": round(100 * (_cpu_seconds(pid) - self._cpu[name]) / wall, 1)
            for name, pid in self.pids.items()
        }
        threads = _thread_cpu_seconds(self.pids["node"])
        result["cpu_node_threads_percent"] = {
            name: round(100 * (value - self._threads.get(name, 0.0)) / wall, 1)
            for name, value in sorted(threads.items(), key=lambda item: -item[1])
            if value - self._threads.get(name, 0.0) > 0
        }
        result["machine_busy_percent"] = round(
            100 * (busy - self._machine[0]) / max(total - self._machine[1], 1), 1
        )
        result["loadavg_start"] = [round(v, 2) for v in self.load_start]
        result["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
        return result


def _stop(process: subprocess.Popen, timeout_s: float = 20.0) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def _wait_for(condition, timeout_s: float, what: str, spin_node=None) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise SystemExit(f"timed out after {timeout_s:.0f} s waiting for {what}")
        if spin_node is not None:
            rclpy.spin_once(spin_node, timeout_sec=0.05)
        else:
            time.sleep(0.05)


def _percentiles_ms(values_ns: np.ndarray) -> dict[str, float]:
    if values_ns.size == 0:
        return {"p50": float("nan"), "p95": float("nan"), "p99": float("nan"), "max": float("nan")}
    p50, p95, p99 = np.percentile(values_ns, [50, 95, 99]) / 1e6
    worst = float(values_ns.max()) / 1e6
    return {"p50": round(float(p50), 2), "p95": round(float(p95), 2),
            "p99": round(float(p99), 2), "max": round(worst, 2)}  # fmt: skip


# ---------------------------------------------------------------- load: the subscriber process


def _subscriber(namespace: str, n_cameras: int, out: Path, stop: Path, ready: Path) -> None:
    """Third process: records every label's stamp, DDS source and reception timestamps, and the
    node's /diagnostics, until ``stop`` exists; then writes ``out``."""
    rclpy.init()
    node = Node("load_recorder", namespace=namespace)
    cameras = [f"cam{i:02d}" for i in range(n_cameras)]
    labels: list[tuple[int, int, int, int, int]] = []
    diagnostics: list[tuple[int, dict[str, str]]] = []

    def on_label(index: int):
        # Raw CDR, not deserialised, so that this process takes little CPU from the node.
        def callback(data: bytes, info: dict) -> None:
            sec, nanosec = _CDR_STAMP.unpack_from(data, 4)
            labels.append((index, sec * 1_000_000_000 + nanosec, info["source_timestamp"],
                           info["received_timestamp"], time.time_ns()))  # fmt: skip

        return callback

    def on_diagnostics(message: DiagnosticArray) -> None:
        for status in message.status:
            if status.name == "epipose/calibration":
                diagnostics.append(
                    (time.time_ns(), {value.key: value.value for value in status.values})
                )

    subscriptions = [
        node.create_subscription(
            PointCloud2, f"{camera}/pose3d_label", on_label(i), RESULT_QOS, raw=True
        )  # fmt: skip
        for i, camera in enumerate(cameras)
    ]
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    _wait_for(lambda: all(s.get_publisher_count() > 0 for s in subscriptions) and diagnostics,
              60, "the calibration node's label publishers", spin_node=node)  # fmt: skip
    ready.touch()
    next_check = 0.0
    while True:
        rclpy.spin_once(node, timeout_sec=0.05)
        now = time.monotonic()
        if now >= next_check:
            next_check = now + 0.1
            if stop.exists():
                break
    out.write_text(json.dumps({"labels": labels, "diagnostics": diagnostics}))
    node.destroy_node()
    rclpy.try_shutdown()


# ---------------------------------------------------------------- load: publisher and analysis


def _pose_messages(cameras, points2d, confidence, n_frames: int) -> list[list[bytearray]]:
    """One serialised pose2d cloud per frame and camera, from (C, N, F, 17, 2) detections of N
    people and (C, N, F, 17) confidences (rows shuffled, track ids per camera); the stamp is
    written into it when it is published (``_CDR_STAMP`` at offset 4), so that the publisher
    stays light."""
    from rclpy.serialization import serialize_message

    rng = np.random.default_rng(0)
    messages = []
    for frame in range(n_frames):
        row = []
        for index, camera in enumerate(cameras):
            order = rng.permutation(points2d.shape[1])
            cloud = conversions.pose2d_to_cloud(
                points2d[index, order, frame], confidence[index, order, frame],
                conversions.header(0, conversions.optical_frame(camera.name)),
                ids=order + 10 * index,
            )  # fmt: skip
            row.append(bytearray(serialize_message(cloud)))
        messages.append(row)
    return messages


# A node's main() with rclpy's experimental EventsExecutor in place of rclpy.spin's default.
_EVENTS_MAIN = """
import importlib, sys, rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
module, name = sys.argv.pop(1), sys.argv.pop(1)
rclpy.init(args=sys.argv)
node = getattr(importlib.import_module(module), name)()
executor = EventsExecutor()
executor.add_node(node)
try:
    while rclpy.ok():  # its spin() runs no timers in rclpy 7.1.6 and ignores SIGINT
        executor.spin_once(timeout_sec=0.1)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
finally:
    node.destroy_node()
    rclpy.try_shutdown()
"""


def _node_command(namespace: str, cameras: list[str], parameters: dict[str, str],
                  module: str, executor: str = "default") -> list[str]:  # fmt: skip
    if executor == "events":
        class_name = {"epipose_ros.nodes.calibration": "CalibrationNode",
                      "epipose_ros.nodes.detector": "DetectorNode"}[module]  # fmt: skip
        command = [sys.executable, "-c", _EVENTS_MAIN, module, class_name]
    else:
        command = [sys.executable, "-m", module]
    command += ["--ros-args", "-r", f"__ns:={namespace}",
                "-p", f"cameras:=[{', '.join(cameras)}]"]  # fmt: skip
    for name, value in parameters.items():
        command += ["-p", f"{name}:={value}"]
    return command


def run_load(
    n_cameras: int,
    seconds: float,
    profile: bool = False,
    executor: str = "default",
    arrival: str = "spread",
    people: int = 1,
) -> dict[str, object]:
    """One load run; returns its figures."""
    cameras = [f"cam{i:02d}" for i in range(n_cameras)]
    warmup_frames = int(WARMUP_S * RATE_HZ)
    n_frames = warmup_frames + int(seconds * RATE_HZ)
    scene = make_scene(n_cameras=n_cameras, n_frames=n_frames, noise_px=1.0, names=cameras)
    if people == 1:
        points2d, confidence = scene.points2d[:, None], scene.confidence[:, None]
    else:  # people on crossing paths, seen by the same ring
        walkers = walking_people(people, n_frames, fps=RATE_HZ)
        points2d, confidence, _ = observe(scene.cameras, walkers, noise_px=1.0)
    messages = _pose_messages(scene.cameras, points2d, confidence, n_frames)
    namespace = f"/epipose_bench_{os.getpid()}_{n_cameras}_{arrival}_{executor}_{people}"
    with tempfile.TemporaryDirectory(prefix="epipose_bench_load_") as directory:
        directory = Path(directory)
        calibration = directory / "calibration.json"
        save_calibration(calibration, scene.cameras)
        node_log = open(directory / "node.log", "w")  # noqa: SIM115
        node = subprocess.Popen(
            _node_command(namespace, cameras, {"extrinsics_file": str(calibration)},
                          "epipose_ros.nodes.calibration", executor),
            env=_child_environment(), stdout=node_log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        out, stop, ready = directory / "labels.json", directory / "stop", directory / "ready"
        recorder = subprocess.Popen(
            [sys.executable, __file__, "--role", "subscriber", "--namespace", namespace,
             "--cameras", str(n_cameras), "--out", str(out), "--stop", str(stop),
             "--ready", str(ready)],
            env=_child_environment(),
        )  # fmt: skip
        try:
            rclpy.init()
            publisher_node = Node("load_publisher", namespace=namespace)
            publishers = [publisher_node.create_publisher(PointCloud2, f"{c}/pose2d", RESULT_QOS)
                          for c in cameras]  # fmt: skip
            _wait_for(lambda: all(p.get_subscription_count() > 0 for p in publishers)
                      and ready.exists() and node.poll() is None and recorder.poll() is None,
                      90, "the calibration node and the recorder")  # fmt: skip
            spy = _start_py_spy(node.pid, n_frames / RATE_HZ, directory) if profile else None
            stamps, bursts = _publish(publishers, messages, node, recorder, warmup_frames, arrival)
            cpu = bursts.pop("cpu")
            time.sleep(GRACE_S)
            stop.touch()
            recorder.wait(60)
        finally:
            stop.touch()
            _stop(node)
            _stop(recorder)
            node_log.close()
            rclpy.try_shutdown()
        if recorder.returncode != 0 or not out.exists():
            raise SystemExit(f"the recorder failed (exit {recorder.returncode})")
        recorded = json.loads(out.read_text())
        result = _analyse(recorded, stamps, bursts, n_cameras, warmup_frames)
        result.update(cpu, executor=executor, arrival=arrival, people=people)
        if profile:
            result["profile"] = _py_spy_summary(spy, directory / "node.spy")
    return result


def _publish(publishers, messages, node, recorder, warmup_frames: int, arrival: str):
    """Publish every frame at 30 Hz. ``spread``: each camera's pose goes out at its own stamp
    plus up to ``ARRIVAL_SPREAD_NS`` (so a frame's poses arrive over a few ms, in an order that
    is not the stamps'); ``burst``: all of a frame's poses at once, shuffled, once its latest
    stamp has passed. Returns the stamps (F, C) and, per frame, when its last pose went out and
    how late the publisher was against its plan."""
    rng = random.Random(0)
    n_frames, n_cameras = len(messages), len(publishers)
    period_ns = round(1e9 / RATE_HZ)
    stamps = np.zeros((n_frames, n_cameras), dtype=np.int64)
    last_sent = np.zeros(n_frames, dtype=np.int64)
    late = np.zeros(n_frames, dtype=np.int64)
    window = _CpuWindow({"node": node.pid, "recorder": recorder.pid, "publisher": None})
    start_ns = (time.time_ns() // period_ns + 15) * period_ns  # half a second ahead
    for frame in range(n_frames):
        if frame == warmup_frames:
            window.start()
        instant = start_ns + frame * period_ns
        stamps[frame] = [instant + rng.randint(-JITTER_NS, JITTER_NS) for _ in range(n_cameras)]
        if arrival == "spread":
            plan = sorted((int(stamps[frame, c]) + rng.randint(0, ARRIVAL_SPREAD_NS), c)
                          for c in range(n_cameras))  # fmt: skip
        else:
            order = list(range(n_cameras))
            rng.shuffle(order)
            plan = [(instant + JITTER_NS, c) for c in order]  # no pose before its image
        worst = 0
        for due, camera in plan:
            delay = (due - time.time_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
            message = messages[frame][camera]
            stamp = int(stamps[frame, camera])
            _CDR_STAMP.pack_into(message, 4, stamp // 1_000_000_000, stamp % 1_000_000_000)
            publishers[camera].publish(bytes(message))
            sent = time.time_ns()
            worst = max(worst, sent - due)
        last_sent[frame], late[frame] = sent, worst
        if frame % 30 == 0 and node.poll() is not None:
            raise SystemExit(f"the calibration node exited with {node.returncode}")
    cpu = window.stop()
    return stamps, {"last": last_sent, "late": late, "cpu": cpu}


def _analyse(recorded, stamps, bursts, n_cameras: int, warmup_frames: int) -> dict[str, object]:
    frame_of = {(camera, int(stamp)): frame for (frame, camera), stamp in np.ndenumerate(stamps)}
    labels = np.array(recorded["labels"], dtype=np.int64).reshape(-1, 5)
    frames = np.array([frame_of.get((int(c), int(s)), -1) for c, s in labels[:, :2]], dtype=int)
    unknown = int((frames < 0).sum())
    measured = frames >= warmup_frames
    labels, frames = labels[measured], frames[measured]
    n_frames = stamps.shape[0] - warmup_frames
    per_frame = np.bincount(frames - warmup_frames, minlength=n_frames)
    publish_latency = labels[:, 2] - labels[:, 1]
    receive_latency = labels[:, 3] - labels[:, 1]
    callback_latency = labels[:, 4] - labels[:, 1]
    pipeline = labels[:, 2] - bursts["last"][frames]  # last pose2d written -> label written
    lateness = bursts["late"][warmup_frames:]
    final = recorded["diagnostics"][-1][1] if recorded["diagnostics"] else {}
    keys = ("poses", "sets", "partial_sets", "labels", "label_messages", "rejected",
            "bad_messages", "sync/emitted_complete", "sync/emitted_partial",
            "sync/dropped_unmatched", "sync/rejected_late", "sync/dropped_overflow")  # fmt: skip
    dropped = int((per_frame == 0).sum())
    return {
        "cameras": n_cameras,
        "executor": "default",
        "arrival": "spread",
        "rate_hz": RATE_HZ,
        "seconds": round(n_frames / RATE_HZ, 1),
        "frames": n_frames,
        "pose2d_published": int(n_frames * n_cameras),
        "frames_labelled": int((per_frame > 0).sum()),
        "frames_all_cameras_labelled": int((per_frame == n_cameras).sum()),
        "frames_dropped": dropped,
        "dropped_percent": round(100 * dropped / max(n_frames, 1), 3),
        "labels_received": int(labels.shape[0]),
        "labels_unmatched": unknown,
        "latency_publish_ms": _percentiles_ms(publish_latency),
        "latency_receive_ms": _percentiles_ms(receive_latency),
        "latency_recorder_callback_ms": _percentiles_ms(callback_latency),
        "pipeline_ms": _percentiles_ms(pipeline),
        "publisher_late_ms": _percentiles_ms(lateness),
        "node_totals_with_warmup": {key: final.get(key) for key in keys},
    }


def _start_py_spy(pid: int, seconds: float, directory: Path) -> subprocess.Popen | None:
    """Sample the node's Python stacks (non-blocking, so that it is not paused) while it runs."""
    executable = Path(sys.executable).with_name("py-spy")
    if not executable.exists():
        print("(--profile needs py-spy: .venv/bin/pip install py-spy)", flush=True)
        return None
    return subprocess.Popen(
        [str(executable), "record", "--pid", str(pid), "--duration", str(int(seconds) + 1),
         "--rate", "250", "--nonblocking", "--format", "raw",
         "--output", str(directory / "node.spy")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


# Where the node's CPU goes: the innermost frame of a sample that matches names a category.
_CATEGORIES = (
    ("markers: build MarkerArray", "skeleton_markers", "conversions/display.py"),
    ("publish (rclpy: to C, serialise, DDS write)", "publish", "rclpy/publisher.py"),
    ("labels: build PointCloud2 + headers", "pose3d_to_cloud", "conversions/poses.py"),
    ("labels: build PointCloud2 + headers", "_cloud", "conversions/poses.py"),
    ("labels: build PointCloud2 + headers", "header", "conversions/stamps.py"),
    ("labels: to camera frames", "in_camera", "one_person.py"),
    ("triangulation + gate (label_frame)", "label_frame", "one_person.py"),
    ("pose2d: PointCloud2 -> numpy", "cloud_to_pose2d", "conversions/poses.py"),
    ("pose2d: PointCloud2 -> numpy", "_cloud_values", "conversions/poses.py"),
    ("sync.add", "add", "epipose_core/people/sync.py"),
    ("set -> arrays (RigSession.label)", "label", "people/session.py"),
    ("set -> arrays (_frame)", "single_person_frame", "one_person.py"),
    ("diagnostics", "_publish_diagnostics", "nodes/calibration.py"),
    ("take + deserialise (rclpy)", "_take_subscription", "rclpy/executors.py"),
    ("take + deserialise (rclpy)", "take", "rclpy/subscription.py"),
    ("executor: wait set, dispatch (rclpy)", "", "rclpy/"),
)


def _category(stack: list[str]) -> str:
    for frame in reversed(stack):
        function, _, location = frame.partition(" (")
        function = function.rsplit(".", 1)[-1]
        for name, wanted, where in _CATEGORIES:
            if (not wanted or function == wanted) and where in location:
                return name
    return "other"


def _marker_publish_lines() -> set[int]:
    """Source lines of ``self._markers.publish(...)`` in the node's ``_publish_label``."""
    import ast

    import epipose_ros.nodes.calibration as module

    lines: set[int] = set()
    for node in ast.walk(ast.parse(Path(module.__file__).read_text())):
        if isinstance(node, ast.FunctionDef) and node.name == "_publish_label":
            for call in ast.walk(node):
                function = getattr(call, "func", None)
                if (isinstance(call, ast.Call) and isinstance(function, ast.Attribute)
                        and function.attr == "publish"
                        and getattr(function.value, "attr", "") == "_markers"):  # fmt: skip
                    lines.update(range(call.lineno, call.end_lineno + 1))
    return lines


def _py_spy_summary(spy: subprocess.Popen | None, path: Path) -> str:
    if spy is None:
        return "no profile (py-spy missing)"
    try:
        spy.wait(30)
    except subprocess.TimeoutExpired:
        spy.kill()
        spy.wait()
    if not path.exists():
        return "no profile: py-spy wrote nothing (ptrace not permitted?)"
    totals: dict[str, int] = {}
    marker_lines = _marker_publish_lines()
    for line in path.read_text().splitlines():
        stack_text, _, count_text = line.rpartition(" ")
        if not count_text.isdigit():
            continue
        stack = stack_text.split(";")
        if stack and stack[0].startswith("process") or stack and stack[0].startswith("thread"):
            stack = [frame for frame in stack if " (" in frame]
        count = int(count_text)
        name = _category(stack)
        if name.startswith("publish"):
            callers = [f for f in stack if "._publish_label (" in f]
            if callers:
                line_number = int(callers[-1].rsplit(":", 1)[1].rstrip(")"))
                which = "markers" if line_number in marker_lines else "16 labels"
                name = f"publish {which} (rclpy: to C, serialise, DDS write)"
        totals[name] = totals.get(name, 0) + count
    samples = sum(totals.values())
    rows = [f"py-spy: {samples} samples of the node's busy Python threads (250 Hz, idle left out)"]
    for name, count in sorted(totals.items(), key=lambda item: -item[1]):
        rows.append(f"  {100 * count / max(samples, 1):5.1f} %  {name}")
    return "\n".join(rows)


def _load_row(result: dict) -> str:
    latency, receive = result["latency_publish_ms"], result["latency_receive_ms"]
    target_ms = TARGET_P99_MS if result.get("people", 1) == 1 else TARGET_P99_PEOPLE_MS
    ok = (result["dropped_percent"] <= TARGET_DROPPED_PERCENT
          and latency["p99"] <= target_ms)  # fmt: skip
    return (
        f"| {result['cameras']} | {result.get('people', 1)} | {result['arrival']} "
        f"| {result['executor']} | {result['frames']} "
        f"| {result['frames_labelled']} "
        f"| {result['frames_dropped']} ({result['dropped_percent']:.2f} %) "
        f"| {latency['p50']:.1f} / {latency['p95']:.1f} / {latency['p99']:.1f} / "
        f"{latency['max']:.1f} | {receive['p99']:.1f} "
        f"| {result['pipeline_ms']['p50']:.1f} / {result['pipeline_ms']['p99']:.1f} "
        f"| {result['cpu_node_percent']:.0f} % | {result['machine_busy_percent']:.0f} % "
        f"| {result['loadavg_start'][0]:.2f} -> {result['loadavg_end'][0]:.2f} "
        f"| {'yes' if ok else 'NO'} |"
    )


def bench_load(
    seconds: float,
    profile: bool = False,
    executors: tuple[str, ...] = ("default",),
    people: int = 1,
) -> tuple[list[str], list[dict]]:
    shapes = ((16, "spread", 1), (16, "burst", 1), (4, "spread", 1))
    if people > 1:  # the single-person figure beside it, in the same run
        shapes = ((16, "spread", 1), (16, "spread", people), (16, "burst", people),
                  (4, "spread", people))  # fmt: skip
    runs = [(executor, *shape) for executor in executors for shape in shapes]
    results = []
    for executor, n_cameras, arrival, count in runs:
        print(f"-- load: {n_cameras} cameras, {count} people, {arrival} arrival, {executor} "
              f"executor, {WARMUP_S:.0f} s warm-up + {seconds:.0f} s", flush=True)  # fmt: skip
        result = run_load(n_cameras, seconds, profile, executor, arrival, count)
        profile_text = result.pop("profile", None)
        if profile_text:
            print(profile_text, flush=True)
        print(json.dumps(result), flush=True)
        results.append(result)
    lines = [
        f"Load: the calibration node (own process, known extrinsics of a synthetic ring) fed "
        f"{RATE_HZ:.0f} Hz pose2d per camera over DDS for {seconds:.0f} s after {WARMUP_S:.0f} s "
        f"of warm-up; stamps = wall clock at the frame instant +-{JITTER_NS / 1e6:.0f} ms per "
        f"camera. Arrival *spread*: each pose is published at its stamp + 0-"
        f"{ARRIVAL_SPREAD_NS / 1e6:.0f} ms (order within a frame not the stamps'); *burst*: a "
        "frame's poses all at once, shuffled, after its latest stamp. Latency = the label's DDS "
        "source timestamp (the node's publish) - its pose stamp; receive = reception in a third "
        "process; pipeline = label published - the set's last pose2d published. Dropped = frames "
        f"without any label. Targets: <= {TARGET_DROPPED_PERCENT} % dropped, p99 <= "
        f"{TARGET_P99_MS:.0f} ms (one person) or {TARGET_P99_PEOPLE_MS:.0f} ms (several).",
        "",
        "| cameras | people | arrival | executor | frames | labelled | dropped "
        "| latency p50 / p95 / p99 / max ms | receive p99 ms | pipeline p50 / p99 ms "
        "| node CPU (1 core) | machine busy | load avg 1 min | targets met |",
        "|---:|---:|---|---|---:|---:|---:|---|---:|---|---:|---:|---|---|",
    ]
    lines += [_load_row(result) for result in results]
    return lines, results


# ---------------------------------------------------------------- detector


def _read_video(path: Path) -> list[np.ndarray]:
    import cv2

    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            return frames
        frames.append(frame)


def _bare_detect(streams: dict[str, list[np.ndarray]]) -> dict[str, dict[str, float]]:
    from epipose_core.detectors.backends import MediapipeDetector

    result = {}
    for camera, frames in streams.items():
        detector = MediapipeDetector()
        times, found = [], 0
        for index, frame in enumerate(frames):
            started = time.perf_counter()
            points = detector.detect(frame, index).points
            times.append(time.perf_counter() - started)
            found += points.shape[0]
        detector.close()
        steady = np.array(times[DETECTOR_WARMUP_FRAMES:])
        result[camera] = {
            "frames": len(frames),
            "found": found,
            "ms_per_frame": round(1000 * float(steady.mean()), 2),
            "fps": round(1 / float(steady.mean()), 2),
            "first_frame_ms": round(1000 * times[0], 1),
        }
    return result


def _feed_detector(
    streams: dict[str, list[np.ndarray]], transport: str, dds: str = "default"
) -> dict[str, object]:
    """The detector node in its own process, fed every stream over DDS with at most ``WINDOW``
    unanswered images per camera. ``dds``: Fast DDS's builtin transports (``default``: UDP and
    a shared-memory segment too small for a 1080x1920 image; ``LARGE_DATA``: TCP and big
    shared-memory segments), for both processes."""
    previous = os.environ.get("FASTDDS_BUILTIN_TRANSPORTS")
    if dds != "default":
        os.environ["FASTDDS_BUILTIN_TRANSPORTS"] = dds
    try:
        return _feed_detector_with(streams, transport, dds)
    finally:
        if previous is None:
            os.environ.pop("FASTDDS_BUILTIN_TRANSPORTS", None)
        else:
            os.environ["FASTDDS_BUILTIN_TRANSPORTS"] = previous


def _feed_detector_with(streams, transport: str, dds: str) -> dict[str, object]:
    import cv2

    cameras = list(streams)
    namespace = f"/epipose_bench_{os.getpid()}_detector_{transport}_{dds.lower()}"
    parameters = {"backend": "mediapipe", "image_transport": transport,
                  "reliable_images": "true", "queue_size": str(WINDOW + 2)}  # fmt: skip
    if transport == "compressed":
        payloads = {c: [cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
                        for f in frames] for c, frames in streams.items()}  # fmt: skip
    log = tempfile.NamedTemporaryFile("w+", prefix="epipose_bench_detector_", suffix=".log")
    node = subprocess.Popen(
        _node_command(namespace, cameras, parameters, "epipose_ros.nodes.detector"),
        env=_child_environment(), stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    rclpy.init()
    try:
        feeder = Node("detector_feeder", namespace=namespace)
        image_type, suffix = conversions.image_topic(transport)
        images = {c: feeder.create_publisher(image_type, f"{c}/{suffix}", RESULT_QOS)
                  for c in cameras}  # fmt: skip
        infos = {c: feeder.create_publisher(CameraInfo, f"{c}/camera_info",
                                            qos_profile_sensor_data) for c in cameras}  # fmt: skip
        replies: dict[str, list[int]] = {c: [] for c in cameras}
        found = dict.fromkeys(cameras, 0)
        diagnostics: list[dict[str, str]] = []

        def on_pose(camera: str):
            def callback(message: PointCloud2) -> None:
                replies[camera].append(time.perf_counter_ns())
                found[camera] += message.height

            return callback

        subscriptions = [feeder.create_subscription(PointCloud2, f"{c}/pose2d", on_pose(c),
                                                    RESULT_QOS) for c in cameras]  # fmt: skip
        feeder.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda m: diagnostics.extend({v.key: v.value for v in s.values} for s in m.status
                                         if s.name == "epipose/detector"), 10,
        )  # fmt: skip
        _wait_for(lambda: all(p.get_subscription_count() > 0 for p in images.values())
                  and all(s.get_publisher_count() > 0 for s in subscriptions),
                  120, "the detector node", spin_node=feeder)  # fmt: skip
        sent = dict.fromkeys(cameras, 0)
        window = _CpuWindow({"node": node.pid, "feeder": None})
        window.start()
        started = time.perf_counter_ns()
        last_reply = time.monotonic()
        total = sum(len(frames) for frames in streams.values())
        while sum(len(r) for r in replies.values()) < total:
            for camera, frames in streams.items():
                while sent[camera] < len(frames) and sent[camera] - len(replies[camera]) < WINDOW:
                    index = sent[camera]
                    height, width = frames[index].shape[:2]
                    stamp = 10**18 + index * 33_333_333
                    header = conversions.header(stamp, conversions.optical_frame(camera))
                    info = CameraInfo(header=header, width=width, height=height)
                    infos[camera].publish(info)
                    if transport == "compressed":
                        message = CompressedImage(header=header, format="jpeg",
                                                  data=payloads[camera][index])  # fmt: skip
                    else:
                        message = conversions.array_to_image(frames[index], header)
                    images[camera].publish(message)
                    sent[camera] += 1
            before = sum(len(r) for r in replies.values())
            rclpy.spin_once(feeder, timeout_sec=0.1)
            if sum(len(r) for r in replies.values()) > before:
                last_reply = time.monotonic()
            elif time.monotonic() - last_reply > 60 or node.poll() is not None:
                log.seek(0)
                raise SystemExit(f"the detector node stopped answering:\n{log.read()[-3000:]}")
        elapsed = (time.perf_counter_ns() - started) / 1e9
        cpu = window.stop()
        _wait_for(lambda: diagnostics and int(diagnostics[-1]["published"]) >= total, 5,
                  "the detector's diagnostics", spin_node=feeder)  # fmt: skip
    finally:
        _stop(node)
        rclpy.try_shutdown()
        log.close()
    # steady state: from the reply that ends every camera's warm-up to the last reply
    times = np.sort(np.concatenate([np.array(r) for r in replies.values()]))
    first = max(r[DETECTOR_WARMUP_FRAMES - 1] for r in replies.values())
    steady = times[times > first]
    steady_fps = (steady.size) / ((steady[-1] - first) / 1e9)
    final = diagnostics[-1]
    return {
        "transport": transport,
        "dds": dds,
        "frames": total,
        "found": int(sum(found.values())),
        "seconds": round(elapsed, 2),
        "fps_total": round(float(steady_fps), 2),
        "fps_per_camera": round(float(steady_fps) / len(cameras), 2),
        "fps_total_with_warmup": round(total / elapsed, 2),
        "node_ms_per_frame": float(final["mean_ms_per_frame"]),
        "node_dropped": int(final["dropped_oldest"]),
        "node_errors": int(final["errors"]),
        **cpu,
    }


def bench_detector() -> tuple[list[str], list[dict]]:
    paths = [VIDEOS / f"cam0{i}.mp4" for i in range(1, 5)]
    missing = [str(p.relative_to(ROOT)) for p in paths if not p.exists()]
    if missing:
        return [f"detector: skipped, no footage at {', '.join(missing)} (run "
                "bench/bench_geometry.py --section pose2sim once to fetch it)"], []  # fmt: skip
    try:
        import mediapipe  # noqa: F401
    except ImportError:
        return ["detector: skipped, mediapipe is not installed (extra `mediapipe`)"], []
    streams = {path.stem: _read_video(path) for path in paths}
    sizes = sorted({f"{f[0].shape[1]}x{f[0].shape[0]}" for f in streams.values()})
    print(f"-- detector: bare detect on {len(streams)} streams ({', '.join(sizes)})", flush=True)
    load_before = os.getloadavg()
    bare = _bare_detect(streams)
    load_after = os.getloadavg()
    print(json.dumps({"bare": bare, "loadavg": [load_before[0], load_after[0]]}), flush=True)
    bare_ms = float(np.mean([b["ms_per_frame"] for b in bare.values()]))
    runs = []
    for transport, dds in (("raw", "default"), ("raw", "LARGE_DATA"), ("compressed", "default")):
        print(f"-- detector: node fed {len(streams)} streams, {transport}, Fast DDS {dds}",
              flush=True)  # fmt: skip
        run = _feed_detector(streams, transport, dds)
        run["overhead_vs_bare"] = round(1000 / run["fps_total"] / bare_ms, 2)
        print(json.dumps(run), flush=True)
        runs.append(run)
    per_stream = " / ".join(f"{b['fps']:.1f}" for b in bare.values())
    lines = [
        f"Detector: mediapipe BlazePose (pose_landmark_full) on Pose2Sim Demo_SinglePerson, "
        f"{len(streams)} streams of 100 frames ({', '.join(sizes)}); steady state, the first "
        f"{DETECTOR_WARMUP_FRAMES} frames per stream left out. Bare `detect` per stream "
        f"({', '.join(bare)}): {per_stream} frames/s. The node (one worker thread for all "
        f"cameras) gets reliable images, at most {WINDOW} per camera unanswered, so none is "
        "dropped; 'worker' is the node's own mean time per frame (conversion, detect, publish; "
        "warm-up included).",
        "",
        "| run | frames | frames/s total | frames/s per camera | ms per frame | vs bare detect "
        "| CPU node / machine | load avg 1 min |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
        f"| bare `detect`, one stream at a time (mean of {len(bare)}) "
        f"| {sum(b['frames'] for b in bare.values())} | {1000 / bare_ms:.1f} "
        f"| {1000 / bare_ms:.1f} | {bare_ms:.1f} | 1.00 | - "
        f"| {load_before[0]:.2f} -> {load_after[0]:.2f} |",
    ]
    for run in runs:
        lines.append(
            f"| node, {len(streams)} cameras, {run['transport']}, Fast DDS {run['dds']} "
            f"| {run['frames']} | {run['fps_total']:.1f} "
            f"| {run['fps_per_camera']:.1f} | {1000 / run['fps_total']:.1f} "
            f"(worker {run['node_ms_per_frame']:.1f}) | {run['overhead_vs_bare']:.2f} "
            f"| {run['cpu_node_percent']:.0f} % / {run['machine_busy_percent']:.0f} % "
            f"| {run['loadavg_start'][0]:.2f} -> {run['loadavg_end'][0]:.2f} |"
        )
    return lines, [{"bare": bare, "bare_ms_mean": round(bare_ms, 2)}, *runs]


# ---------------------------------------------------------------- main


def _write_readme(text: str) -> None:
    readme = ROOT / "docs" / "benchmarks.md"
    content = readme.read_text()
    pattern = re.compile(r"(<!-- bench:load:start -->\n).*?(<!-- bench:load:end -->)", re.S)
    if not pattern.search(content):
        raise SystemExit("docs/benchmarks.md has no <!-- bench:load:start/end --> block")
    readme.write_text(pattern.sub(lambda m: m.group(1) + text + "\n" + m.group(2), content))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", choices=("load", "detector"), action="append")
    parser.add_argument("--seconds", type=float, default=40.0, help="load: measured seconds")
    parser.add_argument("--profile", action="store_true", help="load: py-spy the node")
    parser.add_argument("--people", type=int, default=1,
                        help="load: people in view (> 1: beside a one-person run)")  # fmt: skip
    parser.add_argument(
        "--executor",
        choices=("default", "events", "both"),
        default="default",
        help="load: the node's executor (events: rclpy.experimental)",
    )
    parser.add_argument("--write-readme", action="store_true")
    parser.add_argument("--role", choices=("subscriber",), help=argparse.SUPPRESS)
    parser.add_argument("--namespace", help=argparse.SUPPRESS)
    parser.add_argument("--cameras", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--stop", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--ready", type=Path, help=argparse.SUPPRESS)
    arguments = parser.parse_args()
    if arguments.role == "subscriber":
        _subscriber(arguments.namespace, arguments.cameras, arguments.out, arguments.stop,
                    arguments.ready)  # fmt: skip
        return
    chosen = arguments.section or ["load", "detector"]
    blocks, figures = [], {}
    for name in chosen:
        print(f"== {name} (load average {os.getloadavg()[0]:.2f})", flush=True)
        if name == "load":
            executors = ("default", "events") if arguments.executor == "both" else (
                arguments.executor,)  # fmt: skip
            lines, figures["load"] = bench_load(
                arguments.seconds, arguments.profile, executors, arguments.people
            )
        else:
            lines, figures["detector"] = bench_detector()
        blocks.append("\n".join(lines))
    stamp = time.strftime("%Y-%m-%d")
    header = f"_Output of `bench/bench_load.py`, run {stamp} on this 2-core machine._\n"
    block = header + "\n" + "\n\n".join(blocks) + "\n"
    print("<!-- bench:load:start -->")
    print(block + "<!-- bench:load:end -->")
    print(json.dumps({"bench_load": figures, "loadavg": os.getloadavg()}))
    if arguments.write_readme:
        _write_readme(block)
        print("docs/benchmarks.md updated")


if __name__ == "__main__":
    main()
