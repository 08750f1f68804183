"""``limbscan track`` on series made from a phantom's exact ground-truth mesh: radial growth
by known volumes, a local bulge, moved scans, and bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh

from limbscan.cli import main
from limbscan.inputs import RoiSpec
from limbscan.measure.roi import cut_roi
from limbscan.meshio import load_mesh, write_mesh
from limbscan.synth.phantoms import get_phantom
from limbscan.track import synthetic as syn

CUT_MM = 30.0
"""The series' ROI: above z = 30 mm of the reference (the marker frame)."""
STABLE_MM = 90.0
"""The profiled growth leaves the phantom unchanged below this height (above the band)."""
BULGE = (130.0, 45.0)
"""Height (mm) and azimuth (deg) of the 2 mm bulge."""


def _roi_volume(mesh: trimesh.Trimesh) -> float:
    return float(cut_roi(mesh, RoiSpec(height_mm=CUT_MM)).volume)


@pytest.fixture(scope="module")
def series(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The reference phantom and its changed copies as PLY files, with their true ROI changes."""
    root = tmp_path_factory.mktemp("series")
    phantom = get_phantom("tt-conical")
    ref = phantom.mesh
    assert phantom.shape is not None
    v_roi = _roi_volume(ref)
    meshes = {
        "ref": ref,
        # the same surface, tessellated otherwise: no change
        "same": phantom.shape.mesh(n_phi=200, dz_mm=1.2, n_cap=50),
        "grow1": syn.grow_by_volume(ref, 1.0, STABLE_MM, v_roi)[0],
        "grow3": syn.grow_by_volume(ref, 3.0, STABLE_MM, v_roi)[0],
    }
    bulge, centre = syn.add_bulge(ref, *BULGE, amplitude_mm=2.0)
    meshes["bulge"] = bulge
    # uniform growth about the axis (the proximal part grows too), moved on the base
    uniform = syn.grow_by_volume(ref, 3.0, None)[0]
    meshes["uniform3"] = syn.rigid_motion(uniform, 4.0, (0, 0, 1), (3.0, -2.0, 0.0))
    truth = {}
    for name, m in meshes.items():
        write_mesh(m, root / f"{name}.ply")
        truth[name] = 100.0 * (_roi_volume(m if name != "uniform3" else uniform) - v_roi) / v_roi
    return {"root": root, "truth": truth, "centre": centre, "uniform": uniform}


@pytest.fixture(scope="module")
def tracked(series: dict[str, Any]) -> dict[str, Any]:
    """One ``limbscan track`` run over the series, through the CLI."""
    root = series["root"]
    out = root / "out"
    dates = ["2026-01-05,doff=10,ply=3", "2026-01-12", "2026-01-19,label=plus one",
             "2026-02-02T09:30", "2026-02-16", "2026-03-01"]
    names = ["ref", "same", "grow1", "grow3", "bulge", "uniform3"]
    args = [f"{root / n}.ply@{d}" for n, d in zip(names, dates, strict=True)]
    assert main(["track", *args, "--roi-height", str(CUT_MM), "--out", str(out)]) == 0
    doc = json.loads((out / "track.json").read_text())
    return {"out": out, "doc": doc, "scans": {s["label"]: s for s in doc["scans"]}}


def test_volume_changes_match_the_truth(series: dict[str, Any], tracked: dict[str, Any]) -> None:
    scans = tracked["scans"]
    assert series["truth"]["grow3"] == pytest.approx(3.0, abs=1e-6)
    for label, name in (("same", "same"), ("plus one", "grow1"), ("grow3", "grow3"),
                        ("uniform3", "uniform3")):
        change = scans[label]["vs_reference"]["roi_volume_ml"]
        assert change["pct"] == pytest.approx(series["truth"][name], abs=0.2), label
    assert scans["same"]["vs_reference"]["roi_volume_ml"]["verdict"] == "within measurement error"
    assert scans["grow3"]["vs_reference"]["roi_volume_ml"]["verdict"] == "change"
    assert scans["plus one"]["vs_reference"]["roi_volume_ml"]["verdict"] == "change"
    # vs the previous scan: +3 % after +1 % is about +1.98 %
    prev = scans["grow3"]["vs_previous"]["roi_volume_ml"]["pct"]
    assert prev == pytest.approx(100 * (1.03 / 1.01 - 1), abs=0.2)
    assert scans["grow3"]["sock_ply_change_vs_reference"] == pytest.approx(3.0 / 1.1, abs=0.2)
    # the growth is distal: the most distal level grows, the proximal one does not
    levels = [lv["name"] for lv in tracked["doc"]["levels"]]
    per = scans["grow3"]["vs_reference"]
    assert per[f"perimeter_{levels[0]}_mm"]["pct"] > 1.0
    assert abs(per[f"perimeter_{levels[-1]}_mm"]["pct"]) < 0.05
    assert scans["uniform3"]["alignment"]["coarse"] == "in-plane"
    # its proximal band grew too (by 0.8 mm): said, though the in-plane fit is not biased by it
    assert any("proximal band fits" in w for w in scans["uniform3"]["warnings"])
    assert scans["grow3"]["warnings"] == []


def test_bulge_is_found_where_it_was_put(series: dict[str, Any], tracked: dict[str, Any]) -> None:
    m = tracked["scans"]["bulge"]["change_map"]
    assert np.linalg.norm(np.asarray(m["peak_at_mm"]) - series["centre"]) < 10.0
    assert m["peak_mm"] == pytest.approx(2.0, abs=0.2)
    assert abs(m["p95_mm"]) < 0.2                      # the rest of the limb did not change
    # the coloured PLY carries the same map
    ply = next((tracked["out"] / "change_maps").glob("*_bulge.ply"))
    mesh = trimesh.load(ply, process=False)
    change = np.asarray(mesh.metadata["_ply_raw"]["vertex"]["data"]["change_mm"], dtype=float)
    i = int(np.nanargmax(change))
    assert np.linalg.norm(np.asarray(mesh.vertices[i]) - series["centre"]) < 10.0
    colours = np.asarray(mesh.visual.vertex_colors)
    assert colours[i, 0] > colours[i, 2]                # red where it grew


def test_outputs(tracked: dict[str, Any]) -> None:
    out = tracked["out"]
    lines = (out / "track.csv").read_text().splitlines()
    assert len(lines) == 7
    header = lines[0].split(",")
    assert {"date", "roi_volume_ml", "roi_volume_change_ref_pct", "roi_volume_verdict_ref",
            "sock_ply_change_ref", "minutes_since_doffing"} <= set(header)
    first = dict(zip(header, lines[1].split(","), strict=True))
    assert (first["minutes_since_doffing"], first["sock_ply"], first["reference"]) == ("10", "3", "1")
    assert len(list((out / "change_maps").glob("*.png"))) == 5
    page = (out / "track.html").read_text()
    assert 'id="viewer"' in page and "data:image/png;base64," in page
    assert page.count('class="limbscan-viewer"') == 5  # a 3D change map per scan but the reference
    assert not re.search(r"https?://(?!www\.w3\.org/)", page)  # offline: no URL but XML namespaces
    assert "plus one" in page and "2026-02-02T09:30" in page
    assert (out / "trend.png").stat().st_size > 10_000


def test_tilted_and_shifted_scans_are_aligned(series: dict[str, Any], tmp_path: Path) -> None:
    root = series["root"]
    motion: tuple[float, tuple[float, float, float], tuple[float, float, float]] = (
        3.0, (1.0, 0.5, 0.2), (2.0, -1.5, 2.5))
    for name in ("grow3", "bulge"):
        write_mesh(syn.rigid_motion(load_mesh(root / f"{name}.ply"), *motion), tmp_path / f"{name}.ply")
    out = tmp_path / "out"
    assert main(["track", f"{root / 'ref.ply'}@2026-01-05", f"{tmp_path / 'grow3.ply'}@2026-02-05",
                 f"{tmp_path / 'bulge.ply'}@2026-03-05", "--align", "full", "--roi-height", str(CUT_MM),
                 "--levels", "50", "100", "--out", str(out)]) == 0
    scans = json.loads((out / "track.json").read_text())["scans"]
    assert scans[1]["vs_reference"]["roi_volume_ml"]["pct"] == pytest.approx(3.0, abs=0.2)
    assert scans[1]["alignment"]["converged"]
    # the elliptical band fits as well turned by 180 degrees: the least motion is taken
    peak = np.asarray(scans[2]["change_map"]["peak_at_mm"])
    assert np.linalg.norm(peak - series["centre"]) < 10.0
    # unaligned, the cut plane would slice it elsewhere: the alignment mattered
    from limbscan.track.analysis import TrackOptions, track_series
    from limbscan.track.series import load_series

    pair = load_series([f"{root / 'ref.ply'}@2026-01-05", f"{tmp_path / 'grow3.ply'}@2026-02-05"])
    raw = track_series(pair, TrackOptions(align="none", roi=RoiSpec(height_mm=CUT_MM)))
    assert abs(raw.results[1].vs_reference["roi_volume_ml"].pct - 3.0) > 0.5  # type: ignore[operator]


def test_work_folders_and_a_given_mdc(series: dict[str, Any], tmp_path: Path) -> None:
    from limbscan.fileio import write_json
    from limbscan.scanfolder import ScanFolder
    from limbscan.track.analysis import TrackOptions, track_series
    from limbscan.track.mdc import mdc_from_percent
    from limbscan.track.series import load_series

    args = []
    for name, date in (("ref", "2026-01-05"), ("grow3", "2026-03-05")):
        folder = ScanFolder.of_work_dir(tmp_path / f"{name}.limbscan")
        write_mesh(load_mesh(series["root"] / f"{name}.ply"), folder.result_file("limb.ply"))
        write_json(folder.result_file("measurements.json"),
                   {"subject": "P07 left", "roi_spec": {"height_mm": CUT_MM}})
        (tmp_path / name).mkdir()                       # the scan folder: its work folder beside it
        args.append(f"{tmp_path / name}@{date}")
    scans = load_series(args)
    assert [s.label for s in scans] == ["ref", "grow3"] and scans[0].info["subject"] == "P07 left"
    track = track_series(scans, TrackOptions(mdc=mdc_from_percent(5.0), levels_mm=(60.0,)))
    assert track.cut_height_mm == pytest.approx(CUT_MM, abs=0.01)   # the work folder's ROI
    change = track.results[1].vs_reference["roi_volume_ml"]
    assert change.pct == pytest.approx(3.0, abs=0.2)
    assert change.verdict == "within measurement error"              # 3 % < the given 5 %


@pytest.mark.parametrize(("case", "needle"), [
    ("missing", "does not exist"),
    ("one", "at least 2 scans"),
    ("bad-date", "is not a date"),
    ("no-date", "has no date"),
    ("bad-key", "not one of doff"),
    ("unreadable", "could not read mesh"),
    ("reference", "--reference 5"),
])
def test_bad_input_is_one_line(case: str, needle: str, series: dict[str, Any], tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    ref = f"{series['root'] / 'ref.ply'}@2026-01-05"
    other = f"{series['root'] / 'same.ply'}@2026-02-05"
    broken = tmp_path / "broken.ply"
    broken.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    scans = {
        "missing": [ref, f"{tmp_path / 'nope.ply'}@2026-02-05"],
        "one": [ref],
        "bad-date": [ref, f"{series['root'] / 'same.ply'}@2026-13-45"],
        "no-date": [ref, str(series["root"] / "same.ply")],
        "bad-key": [ref, other + ",sock=2"],
        "unreadable": [ref, f"{broken}@2026-02-05"],
        "reference": [ref, other],
    }[case]
    extra = ["--reference", "5"] if case == "reference" else []
    assert main(["track", *scans, *extra, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("limbscan: error:") and needle in err[0], err
    assert not (tmp_path / "out").exists()


def test_help_has_an_example(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["track", "--help"])
    assert "limbscan track visit1.limbscan@2026-01-05" in capsys.readouterr().out
