"""Procedural textures from a seeded numpy RNG.

All noise is band-limited Gaussian noise made in the Fourier domain, so every
texture tiles seamlessly (the renderer repeats them). Images are uint8 RGB.
"""

from __future__ import annotations

import numpy as np

SKIN_TONES: tuple[tuple[int, int, int], ...] = (
    (236, 200, 176),  # light
    (222, 178, 148),
    (198, 146, 112),  # medium
    (172, 120, 86),
    (140, 94, 64),    # brown
    (104, 70, 50),    # dark
)
"""sRGB base colours of painted phantoms."""


def _fft_noise(rng: np.random.Generator, size: int, scale_px: float, channels: int) -> np.ndarray:
    from scipy import fft

    white = rng.standard_normal((channels, size, size), dtype=np.float32)
    fy = np.fft.fftfreq(size).astype(np.float32)
    fx = np.fft.rfftfreq(size).astype(np.float32)
    sigma = 1.0 / (2.0 * np.pi * max(scale_px, 0.5))
    spectrum = np.exp(-0.5 * (fy[:, None] ** 2 + fx[None, :] ** 2) / sigma**2).astype(np.float32)
    out: np.ndarray = fft.irfft2(fft.rfft2(white, workers=1) * spectrum, s=(size, size), workers=1)
    return out


def band_noise(rng: np.random.Generator, size: int, scale_px: float, channels: int = 1) -> np.ndarray:
    """Periodic noise with features about ``scale_px`` texels wide, zero mean, unit std,
    as a float32 (size, size, channels) array. Coarse noise is made at a lower resolution
    and upsampled (periodically), which keeps big textures cheap."""
    import cv2

    factor = 1
    while scale_px / (factor * 2) >= 4.0 and size // (factor * 2) >= 32 and size % (factor * 2) == 0:
        factor *= 2
    small = _fft_noise(rng, size // factor, scale_px / factor, channels)
    if factor > 1:
        pad = 4
        padded = np.pad(small, ((0, 0), (pad, pad), (pad, pad)), mode="wrap")
        n = size // factor + 2 * pad
        big = [cv2.resize(ch, (n * factor, n * factor), interpolation=cv2.INTER_CUBIC) for ch in padded]
        lo = pad * factor
        small = np.stack([b[lo:lo + size, lo:lo + size] for b in big])
    small -= small.mean(axis=(1, 2), keepdims=True)
    small /= small.std(axis=(1, 2), keepdims=True) + 1e-12
    return np.ascontiguousarray(np.moveaxis(small, 0, -1), dtype=np.float32)


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def skin_texture(rng: np.random.Generator, size: int, texels_per_mm: float,
                 tone: tuple[int, int, int]) -> np.ndarray:
    """Skin-coloured paint: a base tone, soft blotches (reddish and darker patches a few cm
    wide), mottling of a few mm, and fine grain, all low contrast."""
    base = np.array(tone, dtype=np.float32)
    blotch = band_noise(rng, size, 12.0 * texels_per_mm, 2)
    mottle = band_noise(rng, size, 2.5 * texels_per_mm, 1)[..., 0]
    fine = band_noise(rng, size, 0.6 * texels_per_mm, 1)[..., 0]
    speck = band_noise(rng, size, 0.35 * texels_per_mm, 1)[..., 0]
    brightness = 1.0 + 0.08 * blotch[..., 0] + 0.06 * mottle + 0.05 * fine
    redness = 0.04 * blotch[..., 1] + 0.015 * mottle
    img = base[None, None, :] * brightness[..., None]
    img[..., 0] *= 1.0 + 0.5 * redness
    img[..., 1] *= 1.0 - 0.4 * redness
    img[..., 2] *= 1.0 - 0.6 * redness
    dots = speck > 2.6  # sparse freckle-like dots
    img[dots] *= 0.82
    return _to_u8(img)


def ground_texture(rng: np.random.Generator, size: int, texels_per_mm: float) -> np.ndarray:
    """Outdoor ground: paving/gravel-like grey-brown with grass-green patches."""
    big = band_noise(rng, size, 60.0 * texels_per_mm, 3)
    mid = band_noise(rng, size, 6.0 * texels_per_mm, 1)[..., 0]
    grain = band_noise(rng, size, 1.2 * texels_per_mm, 1)[..., 0]
    stone = np.array([128, 120, 108], np.float32)
    grass = np.array([92, 118, 64], np.float32)
    mix = 1.0 / (1.0 + np.exp(-2.5 * big[..., 0]))
    img = stone * (1 - mix[..., None]) + grass * mix[..., None]
    img *= (1.0 + 0.12 * big[..., 1:2] + 0.18 * mid[..., None] + 0.12 * grain[..., None])
    return _to_u8(img)


def clutter_texture(rng: np.random.Generator, size: int, texels_per_mm: float,
                    colours: np.ndarray) -> np.ndarray:
    """A busy texture (cloth/cardboard/wood-like) mixing a few colours."""
    n = len(colours)
    fields = band_noise(rng, size, float(rng.uniform(4.0, 25.0)) * texels_per_mm, n)
    weights = np.exp(2.0 * fields)
    weights /= weights.sum(axis=-1, keepdims=True)
    img = weights @ colours.astype(np.float32)
    grain = band_noise(rng, size, 1.0 * texels_per_mm, 1)
    img *= 1.0 + 0.12 * grain
    if rng.random() < 0.5:  # stripes
        period = rng.uniform(10, 40) * texels_per_mm
        k = max(1, round(size / period))
        yy = np.arange(size, dtype=np.float32)[:, None]
        stripes = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * k * yy / size))
        img *= (0.75 + 0.25 * stripes)[..., None]
    return _to_u8(img)


def random_colours(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` sRGB colours, including occasional skin-like ones (segmentation must cope)."""
    import cv2

    hsv = np.stack([rng.uniform(0, 180, n), rng.uniform(30, 150, n), rng.uniform(60, 220, n)], axis=-1)
    cols = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0].astype(float)
    if rng.random() < 0.5:
        cols[0] = np.array(SKIN_TONES[int(rng.integers(len(SKIN_TONES)))], float)
    return cols
