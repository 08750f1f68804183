"""The ONNX salient-object models of stage B and where their weights are found.

:class:`OnnxSegmenter`: any salient-object ONNX model with a ``1x3xHxW`` RGB input
(ImageNet mean/std on [0, 1]) and a ``1x1xHxW`` (or ``1xHxW``) output 0, such as
U²-Netp; the output is min-max normalised and thresholded. Models are looked up in
:func:`models_dir` (``$LIMBSCAN_MODELS``, default ``<repo>/models``), filled by
``scripts/fetch_models.sh``; nothing is downloaded here.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbscan.config import PipelineConfig
from limbscan.errors import InputError, MissingToolError

log = logging.getLogger(__name__)

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def models_dir() -> Path:
    """Folder of the segmentation weights: ``$LIMBSCAN_MODELS`` or ``<repo>/models``."""
    env = os.environ.get("LIMBSCAN_MODELS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "models"


def model_path(name: str) -> Path:
    """Resolve ``masks.model``: a name in :func:`models_dir` or a path to an .onnx file."""
    p = Path(name).expanduser()
    if p.suffix.lower() == ".onnx" or p.is_absolute() or len(p.parts) > 1:
        path = p
    else:
        path = models_dir() / f"{name}.onnx"
    if not path.is_file():
        raise MissingToolError(
            f"segmentation model {path} is missing",
            "run scripts/fetch_models.sh (or set LIMBSCAN_MODELS to the folder holding it, "
            "or masks.backend: grabcut to segment without weights)")
    return path

class OnnxSegmenter:
    """A salient-object ONNX model: ``probability(image_bgr) -> float32 HxW in [0, 1]``."""

    def __init__(self, path: Path, input_size: int = 320, threads: int = 1) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, threads)
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise InputError(f"segmentation model {self.path} cannot be loaded "
                             f"({' '.join(str(exc).split())[:160]})",
                             "use an ONNX file (opset >= 11) or re-run scripts/fetch_models.sh"
                             ) from exc
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise InputError(f"segmentation model {self.path} has {len(inputs)} inputs, "
                             "expected one 1x3xHxW image",
                             "export the model with a single image input")
        shape = list(inputs[0].shape)
        if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
            raise InputError(f"segmentation model {self.path} takes input of shape {shape}, "
                             "expected 1x3xHxW (RGB)",
                             "export the model with an NCHW RGB input")
        self.input_name = inputs[0].name
        h = shape[2] if isinstance(shape[2], int) and shape[2] > 0 else input_size
        w = shape[3] if isinstance(shape[3], int) and shape[3] > 0 else input_size
        if (h, w) != (input_size, input_size) and isinstance(shape[2], int):
            log.debug("model %s has a fixed %dx%d input (masks.input_size=%d ignored)",
                      self.path.name, w, h, input_size)
        self.size = (int(w), int(h))
        out_shape = list(self.session.get_outputs()[0].shape)
        if len(out_shape) not in (3, 4):
            raise InputError(f"segmentation model {self.path} gives output 0 of shape "
                             f"{out_shape}, expected 1x1xHxW", "use a salient-object model")

    def preprocess(self, image_bgr: np.ndarray) -> np.ndarray:
        rgb = cv2.cvtColor(cv2.resize(image_bgr, self.size, interpolation=cv2.INTER_AREA),
                           cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
        x = (rgb - IMAGENET_MEAN) / IMAGENET_STD
        return np.ascontiguousarray(x.transpose(2, 0, 1)[None])

    def probability(self, image_bgr: np.ndarray) -> np.ndarray:
        """Min-max normalised output 0, resized to the image (float32 in [0, 1])."""
        out = self.session.run(None, {self.input_name: self.preprocess(image_bgr)})[0]
        pred = np.asarray(out, np.float32).reshape(out.shape[-2], out.shape[-1])
        lo, hi = float(pred.min()), float(pred.max())
        pred = (pred - lo) / (hi - lo) if hi > lo else np.zeros_like(pred)
        h, w = image_bgr.shape[:2]
        return cv2.resize(pred, (w, h), interpolation=cv2.INTER_LINEAR)


def describe_model(model: OnnxSegmenter | None) -> dict[str, Any]:
    if model is None:
        return {}
    return {"model": str(model.path), "input_size": list(model.size)}


def load_segmenter(config: PipelineConfig) -> OnnxSegmenter | None:
    """The configured ONNX model (None for the GrabCut backend); fails before any work."""
    cfg = config.masks
    if cfg.backend != "onnx":
        return None
    return OnnxSegmenter(model_path(cfg.model), cfg.input_size, config.runtime.n_threads())
