"""Builds bags/real.mcap: Pose2Sim's Demo_SinglePerson, real footage of 4 cameras.

    .venv/bin/python bags/make_real_bag.py                     # bags/real.mcap as committed
    .venv/bin/python bags/make_real_bag.py --out rig.mcap --scale 0.5 --quality 90

The videos and their Qualisys calibration come from the ``pose2sim`` wheel on PyPI (BSD-3-Clause,
David Pagnon): ``pip download --no-deps`` into ``bench/.cache`` once, only the demo folder
unzipped, never installed (``bench/pose2sim_demo.py``, shared with the benchmarks). The bag is
``epipose bag from-videos`` of the four videos: images downscaled and JPEG-compressed,
camera_info with the Qualisys intrinsics scaled to match, and the Qualisys extrinsics as
``/epipose/reference_extrinsics``. The calibration file itself is copied beside the bag
(``real_Calib.qca.txt``): ``epipose eval --reference-calibration`` scores against it.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from pose2sim_demo import DEMO_NAMES, POSE2SIM_VERSION, pose2sim_demo  # noqa: E402

from epipose_ros.commands.make_bags import bag_from_videos  # noqa: E402

# 1080x1920 -> 270x480 keeps BlazePose finding the person in every frame of every camera and
# the self-calibration within a degree of Qualisys; quality 75 keeps 400 images near 7 MB.
SCALE = 0.25
QUALITY = 75


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "bags" / "real.mcap")
    parser.add_argument("--scale", type=float, default=SCALE, help="image size factor (0-1]")
    parser.add_argument("--quality", type=int, default=QUALITY, help="JPEG quality 1-100")
    parser.add_argument("--max-frames", type=int, help="default: all 100")
    arguments = parser.parse_args(argv)
    demo = pose2sim_demo()
    if demo is None:
        print(f"could not get pose2sim=={POSE2SIM_VERSION} from PyPI", file=sys.stderr)
        return 1
    path = bag_from_videos(
        [demo / "videos" / f"{name}.mp4" for name in DEMO_NAMES],
        arguments.out,
        demo / "calibration" / "Calib.qca.txt",
        jpeg_quality=arguments.quality,
        max_frames=arguments.max_frames,
        scale=arguments.scale,
    )
    calibration = shutil.copyfile(
        demo / "calibration" / "Calib.qca.txt", arguments.out.with_name("real_Calib.qca.txt")
    )
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB) and {calibration}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
