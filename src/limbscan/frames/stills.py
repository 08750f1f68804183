"""Stage frames on a set of photos: reading, scoring and rejecting blurred ones (see
:mod:`limbscan.frames`)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbscan.errors import InputError
from limbscan.frames.select import score_image
from limbscan.logs import progress


def read_still(path: Path) -> np.ndarray:
    # IMREAD_COLOR applies the EXIF orientation, so the image is upright.
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"photo {path} cannot be read",
                         "remove it or replace it with a JPEG/PNG that opens")
    return image


def score_stills(stills: Sequence[Path], score_width: int
                 ) -> tuple[np.ndarray, tuple[int, int] | None]:
    """Sharpness of every photo and their common upright size (None: no photos).

    Raises :class:`InputError` for a photo that cannot be read or differs in size."""
    scores: list[float] = []
    size: tuple[int, int] | None = None
    for path in progress(stills, "scoring photos"):
        image = read_still(path)
        h, w = image.shape[:2]
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            raise InputError(f"photo {path} is {w}x{h} (upright) but {stills[0].name} is "
                             f"{size[0]}x{size[1]}",
                             "take all photos in one orientation and resolution, or remove the "
                             "odd ones")
        scores.append(score_image(image, score_width))
    return np.asarray(scores), size


def select_stills(stills: Sequence[Path], s: np.ndarray, blur_ratio: float
                  ) -> tuple[float, float, list[int], list[str]]:
    """The median sharpness, the blur floor (``blur_ratio`` of the median), the positions
    of the photos kept and the names of those rejected as blurred."""
    median = float(np.median(s))
    floor = blur_ratio * median
    keep = [i for i in range(len(s)) if s[i] >= floor]
    blurred = [stills[i].name for i in range(len(s)) if s[i] < floor]
    return median, floor, keep, blurred


def still_frame(path: Path, size: tuple[int, int], frame_size: tuple[int, int]) -> np.ndarray:
    """A photo of upright ``size`` read again and resized to ``frame_size``."""
    image = read_still(path)
    if frame_size != size:
        image = cv2.resize(image, frame_size, interpolation=cv2.INTER_AREA)
    return image


def stills_report(stills: Sequence[Path], size: tuple[int, int], frame_size: tuple[int, int],
                  s: np.ndarray, median: float, floor: float, keep: list[int],
                  blurred: list[str]) -> dict[str, Any]:
    """Stage frames' report on a set of photos: sizes, counts and every photo's fate."""
    kept_set = set(keep)
    return {
        "kind": "stills", "source": [p.name for p in stills], "upright_size": list(size),
        "frame_size": list(frame_size), "median_sharpness": median, "blur_floor": floor,
        "decoded": len(s), "selected": len(keep), "selected_indices": keep, "rejected": blurred,
        "frames": [{"index": i, "source": stills[i].name, "sharpness": round(float(s[i]), 3),
                    "selected": i in kept_set,
                    "reason": "selected" if i in kept_set else "blurred (below the floor)"}
                   for i in range(len(s))],
    }
