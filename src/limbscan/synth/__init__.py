"""Synthetic rendered scans with exact ground truth (``limbscan synth``).

``synthesize(phantom, out, preset, seed)`` writes a normal scan folder plus
``ground_truth/``; ``phantom_info(name)`` gives a phantom's facts (analytic
volume, height, ...) without rendering.
"""

from limbscan.synth.phantoms import PARAMETRIC, get_phantom, phantom_info
from limbscan.synth.scan import PRESETS, SYNTH_PRESETS, SynthConfig, SynthResult, preset_config, synthesize

__all__ = ["PARAMETRIC", "PRESETS", "SYNTH_PRESETS", "SynthConfig", "SynthResult", "get_phantom",
           "phantom_info", "preset_config", "synthesize"]
