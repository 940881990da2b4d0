"""The `epipose` command line. Subcommands import what they need when they run."""

from __future__ import annotations

import argparse
import logging
import sys


def _demo(arguments: argparse.Namespace) -> int:
    from epipose_core.demo import run_geometry_demo

    run_geometry_demo(
        arguments.out, arguments.cameras, arguments.frames, arguments.noise, seed=arguments.seed
    )
    return 0


def _convert_calibration(arguments: argparse.Namespace) -> int:
    from epipose_core.calibration_io import load_calibration, save_calibration

    cameras = load_calibration(arguments.source)
    if arguments.target.lower().endswith((".yaml", ".yml")) and len(cameras) > 1:
        stem = arguments.target.rsplit(".", 1)[0]
        for camera in cameras:
            save_calibration(f"{stem}_{camera.name}.yaml", [camera])
            print(f"wrote {stem}_{camera.name}.yaml")
        return 0
    save_calibration(arguments.target, cameras, units=arguments.units)
    print(f"wrote {arguments.target} ({len(cameras)} cameras)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="epipose", description="3D human pose from uncalibrated cameras (EpipolarPose)"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser(
        "demo", help="self-calibrate a generated camera rig and report the errors"
    )
    demo.add_argument("--out", default="out/demo", help="folder for the picture and calibration")
    demo.add_argument("--cameras", type=int, default=4)
    demo.add_argument("--frames", type=int, default=300)
    demo.add_argument("--noise", type=float, default=1.5, help="2D noise in pixels")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(handler=_demo)

    convert = commands.add_parser(
        "convert-calibration",
        help="convert between calibration formats (.json, .toml, .qca.txt, .yaml)",
    )
    convert.add_argument("source")
    convert.add_argument("target", help=".json (epipose), .toml (Pose2Sim) or .yaml (camera_info)")
    convert.add_argument("--units", default="m", help="what one unit of translation is")
    convert.set_defaults(handler=_convert_calibration)
    return parser


def main(argv: list[str] | None = None) -> int:
    arguments = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if arguments.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return arguments.handler(arguments)
    except (ValueError, OSError) as error:
        print(f"epipose {arguments.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
