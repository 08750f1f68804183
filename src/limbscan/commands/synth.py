"""``limbscan synth``: render a synthetic scan with exact ground truth."""

from __future__ import annotations

import argparse
import logging

from limbscan.errors import InputError

log = logging.getLogger(__name__)

PHANTOM_HELP = "tt-conical, tt-cylindrical, tf-aqua, tf-ischial, or mesh:PATH (STL/PLY/OBJ in mm)"


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got '{text}'") from exc
    return w, h


def _pair(text: str) -> tuple[float, float]:
    try:
        k1, k2 = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected K1,K2, got '{text}'") from exc
    return k1, k2


def _markers(text: str) -> tuple[str, float]:
    try:
        name, size = text.rsplit(":", 1)
        return name, float(size)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected DICTIONARY:SIZE_MM, got '{text}'") from exc


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "synth", parents=[common], help="render a synthetic scan with exact ground truth",
        description="Render a synthetic scan folder (video.mp4 or photos/, camera.yaml, scan.yaml) of a "
                    "limb phantom on the ArUco base, with exact ground truth in ground_truth/ "
                    "(limb.ply, cameras.json, markers.json, phantom.json, masks/).")
    p.add_argument("--phantom", required=True, help=PHANTOM_HELP)
    p.add_argument("--preset", default="ci", choices=("ci", "video", "photo", "4k"),
                   help="ci: 960x540 7 s video; video: 1920x1080 120 s; photo: 60 stills 4000x3000; "
                        "4k: 3840x2160 120 s (default: ci)")
    p.add_argument("--seed", type=int, default=0, help="random seed (textures, path, imperfections)")
    p.add_argument("--out", required=True, help="output scan folder (must be new or empty)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--size", type=_size, default=None, metavar="WxH", help="override the image size")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="video path length (s)")
    p.add_argument("--shots", type=int, default=None, help="number of stills (photo preset)")
    p.add_argument("--distortion", type=_pair, default=None, metavar="K1,K2",
                   help="radial lens distortion (camera.yaml model OPENCV), e.g. -0.06,0.02")
    p.add_argument("--blur-fraction", type=float, default=None, help="fraction of motion-blurred frames")
    p.add_argument("--no-blur", action="store_true", help="no motion blur")
    p.add_argument("--no-noise", action="store_true", help="no sensor noise")
    p.add_argument("--no-exposure", action="store_true", help="no exposure variation")
    p.add_argument("--crf", type=int, default=None, help="x264 quality (lower is better)")
    p.add_argument("--mask-every", type=int, default=None, metavar="N",
                   help="ground-truth masks for every N-th frame")
    p.add_argument("--markers", type=_markers, default=None, metavar="DICT:MM",
                   help="marker dictionary and side, e.g. DICT_6X6_250:30 (default DICT_4X4_50:20)")
    p.add_argument("--lens-blur", type=float, default=None, metavar="SIGMA",
                   help="Gaussian lens blur of every frame, SIGMA px in linear light (defocus)")
    p.add_argument("--sharpen", type=float, default=None, metavar="AMOUNT",
                   help="unsharp mask on the encoded frames (a phone's processing), e.g. 1.0")
    p.add_argument("--shading", type=float, default=None, metavar="DEPTH",
                   help="uneven light: each frame darkened by up to DEPTH (0-0.9) along a "
                        "random direction, e.g. 0.5")
    p.add_argument("--azimuth-gap", type=float, default=None, metavar="DEG",
                   help="leave a sector of DEG degrees (0-270) of the path around the limb unfilmed "
                        "(a capture that skips one side, for limbscan check)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from limbscan.synth import synthesize

    overrides: dict[str, object] = {
        "duration_s": args.duration, "shots": args.shots, "distortion": args.distortion,
        "blur_fraction": 0.0 if args.no_blur else args.blur_fraction, "crf": args.crf,
        "mask_every": args.mask_every, "lens_blur_px": args.lens_blur, "sharpen": args.sharpen,
        "shading": args.shading, "azimuth_gap_deg": args.azimuth_gap,
    }
    if args.markers is not None:
        overrides["marker_dictionary"], overrides["marker_size_mm"] = args.markers
    if args.size is not None:
        overrides["width"], overrides["height"] = args.size
    if args.no_noise:
        overrides["noise_sigma"], overrides["shot_noise"] = 0.0, 0.0
    if args.no_exposure:
        overrides["exposure_variation"] = 0.0
    if args.mask_every is not None and args.mask_every < 1:
        raise InputError(f"--mask-every must be at least 1, got {args.mask_every}")
    result = synthesize(args.phantom, args.out, preset=args.preset, seed=args.seed,
                        overwrite=args.overwrite, **overrides)
    log.info("wrote %s (%d frames, %.1f s)", result.out, result.n_frames, result.seconds)
    return 0
