"""Known-answer tests of ``limbscan repeatability``: medoid, pooled SD and MDC."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from limbscan.cli import main
from limbscan.validation.repeatability import MDC_FACTOR, bias_and_mdc, mdc95, surface_repeatability

R = 50.0


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=5, radius=R)
    m.apply_translation([0.0, 0.0, 60.0])
    return m


def _noisy(mesh: trimesh.Trimesh, sigma: float, seed: int) -> trimesh.Trimesh:
    rng = np.random.default_rng(seed)
    out = mesh.copy()
    out.vertices = mesh.vertices + mesh.vertex_normals * rng.normal(0.0, sigma, (len(mesh.vertices), 1))
    return out


def test_mdc_formula() -> None:
    assert MDC_FACTOR == pytest.approx(2.772, abs=1e-3)
    assert mdc95(0.14) == pytest.approx(1.96 * math.sqrt(2) * 0.14)


def test_clean_medoid_pooled_sd_and_mdc(sphere: trimesh.Trimesh) -> None:
    """A noise-free scan among noisy repeats is the medoid; distances from it to the
    repeats have SD sigma, so MDC95 = 1.96*sqrt(2)*sigma."""
    sigma = 0.2
    meshes = [
        _noisy(sphere, sigma, 1),
        _noisy(sphere, sigma, 2),
        sphere.copy(),
        _noisy(sphere, sigma, 3),
        _noisy(sphere, sigma, 4),
    ]
    rep, _ = surface_repeatability(meshes, align=False)
    assert rep.medoid_index == 2
    assert rep.pooled_sd_mm == pytest.approx(sigma, rel=0.04)
    assert rep.mdc_mm == pytest.approx(1.96 * math.sqrt(2) * rep.pooled_sd_mm, rel=1e-12)
    assert rep.mdc_mm == pytest.approx(1.96 * math.sqrt(2) * sigma, rel=0.04)
    # Per-vertex SD over 4 repeats scatters around sigma (chi distribution, mean ~0.92 sigma).
    assert np.nanmean(rep.per_vertex_sd_mm) == pytest.approx(0.92 * sigma, rel=0.06)
    assert np.nanmedian(rep.per_vertex_p95_mm) > np.nanmedian(rep.per_vertex_sd_mm)
    assert rep.matched_fraction == 1.0


def test_all_noisy_pooled_sd_is_sqrt2_sigma(sphere: trimesh.Trimesh) -> None:
    """When the medoid is itself noisy, its noise adds: pooled SD = sqrt(2)*sigma."""
    sigma = 0.15
    meshes = [_noisy(sphere, sigma, s) for s in range(10, 14)]
    rep, _ = surface_repeatability(meshes, align=False)
    assert rep.pooled_sd_mm == pytest.approx(math.sqrt(2) * sigma, rel=0.05)


def test_surface_figures_stay_inside_the_roi(sphere: trimesh.Trimesh) -> None:
    """Repeats noisy only low on the limb (below the ROI's cut): with the ROI their noise
    does not count (the per-vertex SD there is NaN); over the whole mesh it does."""
    from limbscan.inputs import RoiSpec
    from limbscan.validation.accuracy import CompareOptions
    from limbscan.validation.repeatability import repeatability

    def low_noise(seed: int) -> trimesh.Trimesh:
        rng = np.random.default_rng(seed)
        out = sphere.copy()
        low = (sphere.vertices[:, 2] < 40.0)[:, None]
        noise = rng.normal(0.0, 1.0, (len(sphere.vertices), 1))
        out.vertices = sphere.vertices + low * sphere.vertex_normals * noise
        return out

    meshes = [sphere.copy()] + [low_noise(s) for s in range(4)]
    names = [f"rep{i}" for i in range(5)]
    whole = repeatability(meshes, names, options=CompareOptions(align=False))
    roi = repeatability(meshes, names, options=CompareOptions(align=False, roi=RoiSpec(height_mm=50.0)))
    assert whole.surface.pooled_sd_mm > 0.3
    assert roi.surface.pooled_sd_mm < 0.02
    sd, z = roi.surface.per_vertex_sd_mm, roi.medoid.vertices[:, 2]
    assert np.isnan(sd[z < 49.0]).all() and np.isfinite(sd[z > 51.0]).all()


def test_open_medoid_keeps_the_roi(sphere: trimesh.Trimesh) -> None:
    """An open mesh (a hole low on the limb) still gets its ROI: the cut is placed without
    closing the mesh (the cut-and-cap route fell back to the whole mesh)."""
    from limbscan.inputs import RoiSpec
    from limbscan.validation.accuracy import CompareOptions
    from limbscan.validation.repeatability import repeatability

    low = (sphere.vertices[:, 2] < 40.0)[:, None]

    def low_noise(seed: int) -> trimesh.Trimesh:
        noise = np.random.default_rng(seed).normal(0.0, 1.0, (len(sphere.vertices), 1))
        out = sphere.copy()
        out.vertices = sphere.vertices + low * sphere.vertex_normals * noise
        return out

    def holed(m: trimesh.Trimesh) -> trimesh.Trimesh:
        out = m.copy()
        out.update_faces(m.triangles_center[:, 2] > 15.0)
        return out

    meshes = [holed(sphere)] + [holed(low_noise(s)) for s in range(4)]
    assert not meshes[0].is_watertight
    roi = repeatability(meshes, [f"rep{i}" for i in range(5)],
                        options=CompareOptions(align=False, roi=RoiSpec(height_mm=50.0)))
    assert roi.surface.pooled_sd_mm < 0.02
    assert not any("whole medoid" in w for w in roi.warnings)


def test_bias_and_mdc_known_values() -> None:
    ref = 1000.0
    vols = [1010.0, 1000.0, 1020.0, 1010.0]
    out = bias_and_mdc(vols, ref)
    errors = np.array([1.0, 0.0, 2.0, 1.0])
    assert out["bias_pct"] == pytest.approx(1.0)
    assert out["mdc_pct"] == pytest.approx(1.96 * math.sqrt(2) * np.std(errors, ddof=1))
    assert out["min_difference"] == 0.0 and out["max_difference"] == 20.0
    no_ref = bias_and_mdc(vols, None)
    assert no_ref["bias_pct"] is None
    assert no_ref["mdc_pct"] == pytest.approx(
        1.96 * math.sqrt(2) * np.std(vols, ddof=1) / np.mean(vols) * 100
    )


def test_cli_with_reference(tmp_path: Path, sphere: trimesh.Trimesh) -> None:
    ref = tmp_path / "ref.ply"
    sphere.export(ref)
    paths = []
    for i, s in enumerate((1.002, 1.004, 1.003, 1.001)):
        m = sphere.copy()
        m.vertices = (m.vertices - [0, 0, 60]) * s + [0, 0, 60]
        paths.append(tmp_path / f"rep{i}.ply")
        m.export(paths[-1])
    out, png = tmp_path / "r.json", tmp_path / "sd.png"
    code = main(
        [
            "repeatability",
            *map(str, paths),
            "--reference",
            str(ref),
            "--no-align",
            "--json",
            str(out),
            "--png",
            str(png),
        ]
    )
    assert code == 0
    data = json.loads(out.read_text())
    errs = np.array([(s**3 - 1) * 100 for s in (1.002, 1.004, 1.003, 1.001)])
    assert data["figures"]["volume_bias_pct"] == pytest.approx(errs.mean(), rel=1e-3)
    assert data["figures"]["volume_mdc_pct"] == pytest.approx(
        1.96 * math.sqrt(2) * np.std(errs, ddof=1), rel=1e-3
    )
    # Perimeter error per scan = mean over the reference's 10 slices (heights -45..45 mm
    # from the centre) of sqrt((sR)^2 - h^2) / sqrt(R^2 - h^2) - 1.
    h = np.arange(-45.0, 46.0, 10.0)
    per = [
        np.mean(np.sqrt((s * R) ** 2 - h**2) / np.sqrt(R**2 - h**2) - 1) * 100
        for s in (1.002, 1.004, 1.003, 1.001)
    ]
    assert data["figures"]["perimeter_bias_pct"] == pytest.approx(np.mean(per), abs=0.02)
    # Medoid: one of the two middle scales.
    assert data["medoid"] in (str(paths[0]), str(paths[2]))
    assert {c["key"] for c in data["checks"]} == {
        "volume_bias_pct",
        "perimeter_bias_pct",
        "volume_mdc_pct",
        "perimeter_mdc_pct",
    }
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_needs_three_meshes(
    tmp_path: Path, sphere: trimesh.Trimesh, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "a.ply"
    sphere.export(p)
    assert main(["repeatability", str(p), str(p)]) == 2
    assert "at least 3" in capsys.readouterr().err


def test_repeats_in_different_frames_are_aligned() -> None:
    """Three noisy repeats of an asymmetric phantom, each moved rigidly: after alignment
    the pooled SD is that of two independent noisy surfaces (sqrt(2)*sigma)."""
    from scipy.spatial.transform import Rotation

    from limbscan.synth.phantoms import get_phantom

    base = get_phantom("tf-ischial").mesh
    sigma = 0.1
    meshes = []
    for seed in range(3):
        m = _noisy(base, sigma, 100 + seed)
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
        T[:3, 3] = [20.0 * seed, -10.0, 5.0]
        m.apply_transform(T)
        meshes.append(m)
    rep, aligned = surface_repeatability(meshes, align=True)
    assert all(r.converged for r in rep.registrations)
    assert rep.pooled_sd_mm == pytest.approx(math.sqrt(2) * sigma, rel=0.1)
    # Aligned repeats lie on the medoid's frame: their centroids coincide.
    centroids = np.array([m.vertices.mean(axis=0) for m in aligned])
    assert np.ptp(centroids, axis=0).max() < 0.1
