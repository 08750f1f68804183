"""``limbscan study``: tables, bias/MDC, ANOVA and the accepted table formats."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
import yaml
from scipy import stats

from limbscan.cli import main
from limbscan.errors import InputError
from limbscan.inputs import RoiSpec
from limbscan.validation.accuracy import CompareOptions
from limbscan.validation.study import load_table, run_study

SCALES = {"video": (1.001, 0.03), "photo": (0.995, 0.08)}


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two limb models x two modalities x 3 repeats: scaled copies with noise."""
    root = tmp_path_factory.mktemp("study")
    rng = np.random.default_rng(0)
    models = {
        "sphere": trimesh.creation.icosphere(subdivisions=4, radius=45.0),
        "capsule": trimesh.creation.capsule(height=70, radius=30, count=[40, 40]),
    }
    rows = []
    for name, m in models.items():
        m.apply_translation([0, 0, -m.bounds[0][2] + 5])
        m.export(root / f"{name}_ref.ply")
        rows.append(
            {
                "scan": f"{name}-ref",
                "mesh": f"{name}_ref.ply",
                "limb_model": name,
                "modality": "reference",
                "repeat": "",
            }
        )
        c = m.bounds.mean(axis=0)
        for mod, (s, sig) in SCALES.items():
            for r in range(3):
                t = m.copy()
                t.vertices = (
                    c + (t.vertices - c) * s + m.vertex_normals * rng.normal(0, sig, (len(m.vertices), 1))
                )
                fn = f"{name}_{mod}_{r}.ply"
                t.export(root / fn)
                rows.append(
                    {
                        "scan": f"{name}-{mod}-{r}",
                        "mesh": fn,
                        "limb_model": name,
                        "modality": mod,
                        "repeat": r,
                    }
                )
    with open(root / "study.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return root


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _study(table: Path, out: Path, roi: RoiSpec | None = None) -> dict[str, Any]:
    """The study of ``table`` into ``out``, the meshes already in their reference's frame."""
    return run_study(load_table(table), out, CompareOptions(align=False, roi=roi or RoiSpec()))


def test_study_tables_bias_and_anova(study: Path) -> None:
    out = study / "out"
    _study(study / "study.csv", out)
    assert "volume_error_pct" in (out / "anova.md").read_text()
    for name in (
        "scans",
        "accuracy",
        "table_s1_volume",
        "table_s2_perimeter",
        "table_s3_differences",
        "table_s4_repeatability",
        "anova",
    ):
        assert (out / f"{name}.csv").is_file() and (out / f"{name}.md").read_text().startswith("| ")
    assert len(list(out.glob("sd_map_*.png"))) == 4  # per-vertex SD maps (paper Figure 8 / S1)
    for png in ("figure6_accuracy.png", "figure7_volume_perimeter.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    scans = _read_csv(out / "scans.csv")
    assert len(scans) == 12
    # Volume bias of a group = mean VErel ~ analytic (s^3 - 1) of its scale.
    s1 = {(r["modality"], r["limb_model"]): r for r in _read_csv(out / "table_s1_volume.csv")}
    for mod, (s, _sig) in SCALES.items():
        for model in ("sphere", "capsule"):
            assert float(s1[(mod, model)]["bias_pct"]) == pytest.approx((s**3 - 1) * 100, abs=0.05)
            assert float(s1[(mod, model)]["mdc_pct"]) < 0.5
    assert (
        s1[("photo", "sphere")]["|bias| <= 1%"] == "no" and s1[("video", "sphere")]["|bias| <= 1%"] == "yes"
    )
    # ANOVA = scipy.stats.f_oneway of the per-scan figures grouped by limb model.
    anova = {(r["modality"], r["metric"]): r for r in _read_csv(out / "anova.csv")}
    for mod in SCALES:
        for metric in ("volume_error_pct", "perimeter_error_pct"):
            groups = [
                [float(r[metric]) for r in scans if r["modality"] == mod and r["limb_model"] == m]
                for m in ("capsule", "sphere")
            ]
            expected = stats.f_oneway(*groups)
            assert float(anova[(mod, metric)]["p"]) == pytest.approx(expected.pvalue, rel=1e-3)
            assert float(anova[(mod, metric)]["F"]) == pytest.approx(expected.statistic, rel=1e-3)
    # Repeatability: noisier modality, larger pooled SD and MDC.
    s4 = {(r["modality"], r["limb_model"]): r for r in _read_csv(out / "table_s4_repeatability.csv")}
    assert float(s4[("photo", "sphere")]["pooled_sd_mm"]) > 1.5 * float(
        s4[("video", "sphere")]["pooled_sd_mm"]
    )
    summary = json.loads((out / "study.json").read_text())
    assert len(summary["groups"]) == 4
    # Rerun: compare results are reused (same inputs and options).
    cached = out / "compare" / "sphere-video-0.json"
    before = cached.stat().st_mtime_ns
    _study(study / "study.csv", out)
    assert cached.stat().st_mtime_ns == before


def test_batch_results_table_is_accepted(study: Path) -> None:
    """The 'limbscan batch' results.csv columns, a failed row, references on the side."""
    cols = [
        "scan",
        "folder",
        "work",
        "status",
        "seconds",
        "volume_ml",
        "roi_length_mm",
        "mesh",
        "measurements",
        "limb_model",
        "modality",
        "repeat",
        "error",
    ]
    rows = [
        {
            "scan": f"s{r}",
            "status": "ok",
            "mesh": str(study / f"sphere_video_{r}.ply"),
            "limb_model": "sphere",
            "modality": "video",
            "repeat": r,
        }
        for r in range(3)
    ]
    rows.append(
        {
            "scan": "s9",
            "status": "failed",
            "mesh": "",
            "limb_model": "sphere",
            "modality": "video",
            "repeat": 9,
            "error": "stage sfm failed",
        }
    )
    table = study / "results.csv"
    with open(table, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    t = load_table(table, {"sphere": study / "sphere_ref.ply"})
    assert [s.scan for s in t.scans] == ["s0", "s1", "s2"] and len(t.skipped) == 1
    with pytest.raises(InputError, match="no reference mesh for limb model"):
        load_table(table)


def test_yaml_table_and_aliases(study: Path) -> None:
    data = {
        "scans": [
            {"Mesh Path": f"sphere_photo_{r}.ply", "Limb": "sphere", "Modality": "photo", "rep": r}
            for r in range(3)
        ],
        "references": {"sphere": "sphere_ref.ply"},
    }
    path = study / "study.yaml"
    path.write_text(yaml.safe_dump(data))
    t = load_table(path)
    assert len(t.scans) == 3 and t.scans[0].mesh == study / "sphere_photo_0.ply"
    assert t.references["sphere"] == study / "sphere_ref.ply"


def test_bad_tables(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("scan,mesh,modality\na,a.ply,video\n")
    assert main(["study", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "limb_model" in err and "repeat" in err
    assert main(["study", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_bad_scans_become_warnings(study: Path) -> None:
    """A missing mesh and a mesh in metres are skipped with a warning; the rest is studied."""
    metres = trimesh.load(study / "sphere_video_0.ply")
    metres.apply_scale(0.001)
    metres.export(study / "metres.ply")
    lines = ["scan,mesh,limb_model,modality,repeat", "ref,sphere_ref.ply,sphere,reference,"]
    lines += [f"v{r},sphere_video_{r}.ply,sphere,video,{r}" for r in range(3)]
    lines += ["gone,missing.ply,sphere,video,3", "m,metres.ply,sphere,video,4"]
    table = study / "bad_scans.csv"
    table.write_text("\n".join(lines) + "\n")
    out = study / "out_bad"
    _study(table, out)
    summary = json.loads((out / "study.json").read_text())
    assert sorted(r["scan"] for r in summary["scans"]) == ["v0", "v1", "v2"]
    text = " ".join(summary["warnings"])
    assert "missing.ply" in text and "units mismatch" in text and "--test-scale" not in text


def test_study_surface_repeatability_inside_the_roi(tmp_path: Path) -> None:
    """Repeats noisy only below the ROI's cut: the group's pooled SD and MDC count the ROI
    only (like ``limbscan repeatability``); without a ROI cut the noise shows."""
    ref = trimesh.creation.icosphere(subdivisions=5, radius=50.0)
    ref.apply_translation([0.0, 0.0, 60.0])
    ref.export(tmp_path / "ref.ply")
    rows: list[dict[str, object]] = [
        {"scan": "ref", "mesh": "ref.ply", "limb_model": "sphere", "modality": "reference", "repeat": ""}
    ]
    low = (ref.vertices[:, 2] < 40.0)[:, None]
    for r in range(4):
        noise = np.random.default_rng(r).normal(0, 1.0, (len(ref.vertices), 1))
        t = ref.copy()
        t.vertices = ref.vertices + low * ref.vertex_normals * noise
        t.export(tmp_path / f"rep{r}.ply")
        rows.append({"scan": f"rep{r}", "mesh": f"rep{r}.ply", "limb_model": "sphere",
                     "modality": "video", "repeat": r})
    with open(tmp_path / "study.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    table = tmp_path / "study.csv"
    _study(table, tmp_path / "roi", RoiSpec(height_mm=50.0))
    _study(table, tmp_path / "whole")
    roi = json.loads((tmp_path / "roi" / "study.json").read_text())["groups"][0]
    whole = json.loads((tmp_path / "whole" / "study.json").read_text())["groups"][0]
    assert roi["pooled_sd_mm"] < 0.02 < 0.3 < whole["pooled_sd_mm"]
