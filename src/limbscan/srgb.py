"""The sRGB transfer function (IEC 61966-2-1) between 8-bit encoded values and linear light.

Used by the renderer of ``limbscan synth`` (textures in, frames out) and by stage C
(``markers.image_tone: srgb``).
"""

from __future__ import annotations

import numpy as np


def to_linear(encoded: np.ndarray) -> np.ndarray:
    """0-255 sRGB-encoded values to linear light in [0, 1], float32."""
    v = np.asarray(encoded, np.float32) / 255.0
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def to_srgb(lin: np.ndarray) -> np.ndarray:
    """Linear light (clipped to [0, 1]) to sRGB-encoded values on a 0-255 scale, float32."""
    v = np.clip(np.asarray(lin, np.float32), 0.0, 1.0)
    return (255.0 * np.where(v <= 0.0031308, 12.92 * v,
                             1.055 * np.power(v, 1.0 / 2.4) - 0.055)).astype(np.float32)


def to_srgb8(lin: np.ndarray) -> np.ndarray:
    """:func:`to_srgb` rounded to uint8."""
    return np.clip(np.rint(to_srgb(lin)), 0, 255).astype(np.uint8)
