"""ament_python package: the pure library epipose_core and the ROS 2 adapter epipose_ros."""

import os
from pathlib import Path

from setuptools import find_packages, setup

try:
    from setuptools.command.bdist_wheel import bdist_wheel
except ImportError:  # setuptools < 70.1: an apt ROS's colcon, which builds no wheel
    try:
        from wheel.bdist_wheel import bdist_wheel
    except ImportError:
        bdist_wheel = None

PACKAGE = "epipose_ros"
# `ros2 run epipose_ros <name>` finds these in lib/epipose_ros: colcon's setup.py install puts
# them there (setup.cfg), a wheel carries a launcher of bin/<name> for each (WheelWithRosLaunchers)
ROS_EXECUTABLES = {
    "detector_node": "epipose_ros.nodes.start:detector",
    "calibration_node": "epipose_ros.nodes.start:calibration",
    "inference_node": "epipose_ros.nodes.start:inference",
    "trainer_node": "epipose_ros.nodes.start:trainer",
    "bag_player": "epipose_ros.nodes.bag_player:main",
    "bag_recorder": "epipose_ros.nodes.bag_recorder:main",
}
LAUNCHERS = Path("build", "ros_launchers")


class WheelWithRosLaunchers(bdist_wheel or object):
    """A wheel whose data holds ``lib/epipose_ros/<name>``: pip installs console scripts in bin/,
    where ``ros2 run`` does not look. Each launcher runs ``<prefix>/bin/<name>``."""

    def run(self) -> None:
        LAUNCHERS.mkdir(parents=True, exist_ok=True)
        for name in ROS_EXECUTABLES:
            launcher = LAUNCHERS / name
            launcher.write_text(f'#!/bin/sh\nexec "$(dirname "$0")/../../bin/{name}" "$@"\n')
            os.chmod(launcher, 0o755)
        launchers = [str(LAUNCHERS / name) for name in ROS_EXECUTABLES]
        self.distribution.data_files.append((f"lib/{PACKAGE}", launchers))
        super().run()


setup(
    name=PACKAGE,
    version="0.1.0",
    description="Self-supervised 3D human pose from uncalibrated cameras (EpipolarPose), ROS 2",
    license="Apache-2.0",
    python_requires=">=3.11",
    packages=find_packages(
        include=["epipose_core", "epipose_core.*", "epipose_ros", "epipose_ros.*"]
    ),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", ["config/epipose.yaml"]),
        (f"share/{PACKAGE}/launch", ["launch/epipose.launch.py"]),
    ],
    install_requires=[
        "numpy>=1.24",
        "scipy>=1.10",
        "scikit-learn>=1.3",
        "threadpoolctl>=3",  # also scikit-learn's; one BLAS thread in the calibration
        # mediapipe requires this one; one OpenCV package, since each of them writes cv2/
        "opencv-contrib-python>=4.8",
        "matplotlib>=3.7",
        "pyyaml>=6",
        "tqdm>=4.60",
        "mcap>=1.6",
        "mcap-ros2-support>=0.5",
    ],
    extras_require={
        # Users with an apt ROS 2 Jazzy install leave this out and use the system rclpy.
        "ros": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces"],
        "learn": ["torch>=2.1", "torchvision>=0.16"],
        # the wheel carries BlazePose's two models; ai-edge-litert runs them for the
        # multi-person detector (mediapipe's own graph is the legacy single-person path)
        "mediapipe": ["mediapipe==0.10.14", "ai-edge-litert>=2.4"],
        "dev": [
            "pytest>=7",
            "pytest-xdist>=3.2",
            "hypothesis>=6",
            "ruff>=0.5",
            "mypy>=1.10",
            "rosbags>=0.9",
        ],
        "bench": ["aniposelib>=0.5"],
        # onnx 1.23 needs protobuf >= 5, which mediapipe 0.10.14 refuses (protobuf < 5);
        # onnxscript is what torch's default (torch.export-based) ONNX exporter runs on.
        "onnx": ["onnx>=1.17,<1.23", "onnxscript>=0.5", "onnxruntime>=1.20"],
    },
    entry_points={
        "console_scripts": [
            "epipose = epipose_ros.cli:main",
            *(f"{name} = {target}" for name, target in ROS_EXECUTABLES.items()),
        ]
    },
    cmdclass={"bdist_wheel": WheelWithRosLaunchers} if bdist_wheel else {},
    zip_safe=True,
)
