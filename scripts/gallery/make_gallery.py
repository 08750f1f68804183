#!/usr/bin/env python
"""Render the phantom gallery of docs/stages/synth.md: one eye-level frame of each phantom (seed 0), as JPEG.

    nice -n 10 python scripts/gallery/make_gallery.py
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from limbscan.synth import cameras as cm
from limbscan.synth import markers_base as mb
from limbscan.synth.phantoms import get_phantom
from limbscan.synth.render import Renderer, build_scene

HERE = Path(__file__).resolve().parent
PHANTOMS = {
    "tt-conical": "tt-conical",
    "tt-cylindrical": "tt-cylindrical",
    "tf-aqua": "tf-aqua",
    "tf-ischial": "tf-ischial",
    "mesh-ampscan": "mesh:/work/shared/data/limbs/tt_scan_ampscan.stl",
}


def main() -> None:
    w, h = 960, 540
    K = cm.intrinsics(w, h, 27.9, None).K
    for label, name in PHANTOMS.items():
        ph = get_phantom(name)
        scene = build_scene(ph, mb.layout(), seed=0, texels_per_mm=4.0)
        distance = 600.0 if ph.limb == "TF" else 500.0
        aim = 0.42 * ph.height_mm
        # the ischial phantom's dent (undercut) faces -x: look at it from that side
        elev, az = np.radians(28.0), np.radians(150.0 if label == "tf-ischial" else -60.0)
        centre = np.array([0.0, 0.0, aim]) + distance * np.array(
            [np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
        R, _ = cm.look_at(centre, np.array([0.0, 0.0, aim]))
        renderer = Renderer(scene, w, h)
        img = renderer.render(K, R, -R @ centre)
        renderer.release()
        out = HERE / f"{label}.jpg"
        cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
        print(out)


if __name__ == "__main__":
    main()
