"""The images COLMAP sees (stage D): undistorted PINHOLE frames and masks, and the
copies SIFT reads (background blanked, optionally CLAHE)."""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from limbscan.inputs import CameraIntrinsics
from limbscan.logs import progress


def _link_or_copy(src: Path, dst: Path) -> None:
    if dst.exists():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def prepare_images(
    frames: Sequence[Path],
    masks: Sequence[Path],
    camera: CameraIntrinsics,
    images_dir: Path,
    masks_dir: Path,
) -> CameraIntrinsics:
    """Write the PINHOLE images and masks COLMAP uses; return their intrinsics.

    Frames without distortion are hard-linked (copied across file systems); with
    distortion they are undistorted onto the same K (bilinear for images,
    nearest-neighbour for masks, so masks stay binary)."""
    images_dir.mkdir(parents=True, exist_ok=True)
    masks_dir.mkdir(parents=True, exist_ok=True)
    pinhole = CameraIntrinsics("PINHOLE", camera.width, camera.height,
                               camera.fx, camera.fy, camera.cx, camera.cy)
    maps = None
    if camera.has_distortion:
        maps = cv2.initUndistortRectifyMap(camera.K, camera.dist, None, camera.K,
                                           (camera.width, camera.height), cv2.CV_32FC1)
    for frame, mask in progress(list(zip(frames, masks, strict=True)), "sfm: preparing images"):
        if maps is None:
            _link_or_copy(frame, images_dir / frame.name)
            _link_or_copy(mask, masks_dir / frame.name)
            continue
        img = cv2.imread(str(frame), cv2.IMREAD_UNCHANGED)
        msk = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE)
        if img is None or msk is None:
            raise OSError(f"cannot read {frame if img is None else mask}")
        und = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        # pixels that come from outside the frame are ignored as well
        valid = cv2.remap(np.full(msk.shape, 255, np.uint8), maps[0], maps[1], cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        mund = cv2.remap(msk, maps[0], maps[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)
        mund = np.where((mund > 127) & (valid > 0), 255, 0).astype(np.uint8)
        cv2.imwrite(str(images_dir / frame.name), und)
        cv2.imwrite(str(masks_dir / frame.name), mund)
    return pinhole


def sift_images(images_dir: Path, masks_dir: Path, names: Sequence[str], dst: Path,
                blank_margin_px: int, clahe_clip: float, threads: int) -> None:
    """Write ``dst/<name>``: the image SIFT reads (lossless PNG).

    ``clahe_clip > 0``: grey levels through OpenCV's CLAHE with that clip limit (8x8
    tiles), which lifts the texture of dark or low-contrast skin above SIFT's detection
    threshold. ``blank_margin_px >= 0``: every pixel farther than that from the mask set to
    mid grey. COLMAP's CPU SIFT describes every keypoint it detects and drops the masked
    ones only afterwards; on a textured room most of them lie in the background, and they
    also took the ``max_num_features`` budget. On grey there are none, and the margin keeps
    the real surroundings in the descriptors of keypoints near the mask's edge."""
    dst.mkdir(parents=True, exist_ok=True)
    kernel = None
    if blank_margin_px >= 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                           (2 * blank_margin_px + 1, 2 * blank_margin_px + 1))

    def one(name: str) -> None:
        img = cv2.imread(str(images_dir / name), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise OSError(f"cannot read {images_dir / name}")
        if clahe_clip > 0:
            if img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
            img = cv2.createCLAHE(clipLimit=clahe_clip, tileGridSize=(8, 8)).apply(img)
        if kernel is not None:
            msk = cv2.imread(str(masks_dir / name), cv2.IMREAD_GRAYSCALE)
            if msk is None:
                raise OSError(f"cannot read {masks_dir / name}")
            keep = cv2.dilate((msk > 127).astype(np.uint8), kernel) > 0
            img[~keep] = 128 if img.dtype == np.uint8 else 32768  # 8- or 16-bit frames
        if not cv2.imwrite(str(dst / name), img, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise OSError(f"cannot write {dst / name}")

    with ThreadPoolExecutor(max(1, threads)) as pool:
        list(pool.map(one, names))
