"""Sub-commands of the CLI: each module has ``add_parser(sub, common)`` that registers
its parser with ``func=`` set to a function ``(args) -> exit code``."""

from __future__ import annotations

from types import ModuleType

from limbscan.commands import (
    batch,
    calibrate,
    check,
    compare,
    demo,
    doctor,
    measure,
    repeatability,
    run,
    study,
    synth,
    targets,
    track,
)

COMMANDS: tuple[ModuleType, ...] = (
    run, demo, synth, measure, compare, repeatability, study, calibrate, targets, batch, doctor, track, check,
)
