"""Output manifests: what a finished stage wrote, so that nothing damaged is trusted.

A stage's ``done.json`` records the size and SHA-256 of every file in its folder. Before
a finished stage is skipped, its files are checked against that list; a file missing,
truncated or changed means the stage is re-run (and, through the hash chain, every
stage after it whose input changed)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

Manifest = dict[str, list[int | str]]
"""Relative path -> [size in bytes, sha256 hex]."""

DONE = "done.json"


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def build_manifest(folder: Path) -> Manifest:
    """Every file under ``folder`` except ``done.json``, in path order."""
    out: Manifest = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not (p.parent == folder and p.name == DONE):
            out[p.relative_to(folder).as_posix()] = [p.stat().st_size, file_sha256(p)]
    return out


def manifest_digest(manifest: Manifest) -> str:
    return hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()


def check_manifest(folder: Path, manifest: object) -> str | None:
    """None when every listed file is there with its size and hash; else why not."""
    if not isinstance(manifest, dict) or not manifest:
        return "its done.json lists no outputs"
    for rel, entry in manifest.items():
        path = folder / rel
        if not isinstance(entry, list) or len(entry) != 2:
            return "its done.json is damaged"
        size, digest = entry
        if not path.is_file():
            return f"{rel} is missing"
        if path.stat().st_size != size:
            return f"{rel} has changed size ({path.stat().st_size} bytes, {size} when written)"
        if file_sha256(path) != digest:
            return f"{rel} has changed since it was written"
    return None
