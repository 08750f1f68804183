"""The per-scan work folder: the one object that owns every path of a scan.

Layout (``<work>/``)::

    01_frames/   images/frame_XXXXXX.png, [marker_frames/], camera.json, report.json, sharpness.png
    02_masks/    masks/frame_XXXXXX.png, report.json, contact_sheet.jpg
    03_markers/  map.json, cameras.json, observations.json, report.json, map.png
    04_sfm/      database.db, model/ + model_txt/ (COLMAP model, marker frame, mm), images/, masks/,
                 report.json
    05_dense/    points.ply, mesh.ply, report.json, previews/
    06_mesh/     limb.ply, report.json
    07_measure/  measurements.json, measurements.csv, report.json, slices.png
    logs/        limbscan.log, one log per external tool run
    report/      timings.json, report.html
    result/      limb.ply/.stl/.obj, measurements.json/.csv

The folder numbers follow the paper's order of sections; the runner's order is
frames, markers, masks, sfm, dense, smooth, measure (stage B's masks use stage C's
marker map and poses).

The input folder is never written to. The default work folder is a sibling of the
input folder named ``<input name>.limbscan``; ``--work DIR`` chooses another.

Each stage folder is built under a temporary sibling (``.NN_name.partial``) and
renamed into place when the stage has finished and written its ``done.json``; while
a stage is being built, :meth:`ScanFolder.stage_dir` returns the temporary folder,
so stages never need to know.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from limbscan.config import from_dict
from limbscan.errors import ConfigError, InputError, StageError
from limbscan.fileio import (
    atomic_path,
    read_json,
    read_json_dict,
    replace_dir,
    write_bytes,
    write_image,
    write_json,
    write_text,
)
from limbscan.inputs import CameraIntrinsics, InputFolder
from limbscan.records import MarkerMapRecord, MarkerObservations, MarkerPose, TagPose

if TYPE_CHECKING:
    import pycolmap
    import trimesh

STAGE_FOLDERS: dict[str, str] = {
    "frames": "01_frames",
    "masks": "02_masks",
    "markers": "03_markers",
    "sfm": "04_sfm",
    "dense": "05_dense",
    "smooth": "06_mesh",
    "measure": "07_measure",
}


RESULT_MESHES = ("limb.ply", "limb.stl", "limb.obj")
"""The smoothed limb in the axial frame, as ``result/`` publishes it."""
RESULT_ROI_MESHES = ("limb_roi.ply", "limb_roi.stl")
"""The watertight ROI, capped at the cut."""
RESULT_AOP = "limb.aop"
"""The limb for socket CAD/CAM: AOP text (:mod:`limbscan.measure.aop`)."""
RESULT_FILES = (*RESULT_MESHES, *RESULT_ROI_MESHES, RESULT_AOP, "measurements.json",
                "measurements.csv")
"""What ``result/`` publishes from the measure stage's folder."""


def default_work_dir(input_dir: Path) -> Path:
    input_dir = Path(input_dir).resolve()
    return input_dir.parent / f"{input_dir.name}.limbscan"


class ScanFolder:
    """Paths of one scan: its read-only input folder and its work folder."""

    def __init__(self, input_dir: Path, work_dir: Path | None = None) -> None:
        self.input_dir = Path(input_dir).resolve()
        self.work_dir = (Path(work_dir) if work_dir else default_work_dir(self.input_dir)).resolve()
        if self.work_dir == self.input_dir or self.input_dir in self.work_dir.parents:
            raise InputError(f"work folder {self.work_dir} lies inside the input folder "
                             f"{self.input_dir}",
                             "choose a --work folder outside the input folder (it is read-only)")
        self._building: dict[str, Path] = {}

    @classmethod
    def of_work_dir(cls, work_dir: Path) -> ScanFolder:
        """A work folder given alone, to read what it holds (e.g. ``result/``): its input
        folder is taken to be the default one (``X`` beside ``X.limbscan``) and is not read."""
        work = Path(work_dir).resolve()
        stem = work.name.removesuffix(".limbscan")
        return cls(work.parent / (stem if stem and stem != work.name else f"{work.name}.input"), work)

    # ------------------------------------------------------------------ layout
    def create(self) -> None:
        for d in (self.work_dir, self.logs_dir, self.report_dir, self.result_dir):
            d.mkdir(parents=True, exist_ok=True)

    @property
    def logs_dir(self) -> Path:
        return self.work_dir / "logs"

    @property
    def report_dir(self) -> Path:
        return self.work_dir / "report"

    @property
    def result_dir(self) -> Path:
        return self.work_dir / "result"

    @property
    def log_file(self) -> Path:
        return self.logs_dir / "limbscan.log"

    @property
    def timings_file(self) -> Path:
        return self.report_dir / "timings.json"

    @property
    def report_html(self) -> Path:
        return self.report_dir / "report.html"

    def tool_log(self, stage: str, tool: str) -> Path:
        """Log file of one external tool run within a stage."""
        return self.logs_dir / f"{STAGE_FOLDERS[stage]}_{tool}.log"

    @property
    def input(self) -> InputFolder:
        """The scan's input folder (read-only)."""
        return InputFolder(self.input_dir)

    # ------------------------------------------------------------------ stage reports
    def report_file(self, stage: str) -> Path:
        """A stage's ``report.json``."""
        return self.stage_dir(stage) / "report.json"

    def save_report(self, stage: str, report: dict[str, Any]) -> None:
        write_json(self.report_file(stage), report)

    def load_report(self, stage: str) -> dict[str, Any] | None:
        """A finished stage's report (None when the stage has not run or it is unreadable)."""
        return read_json_dict(self.report_file(stage))

    # ------------------------------------------------------------------ stages
    def final_stage_dir(self, stage: str) -> Path:
        return self.work_dir / STAGE_FOLDERS[stage]

    def stage_dir(self, stage: str) -> Path:
        """The folder a stage writes to (its temporary folder while being built)."""
        if stage in self._building:
            return self._building[stage]
        return self.final_stage_dir(stage)

    def done_file(self, stage: str) -> Path:
        return self.final_stage_dir(stage) / "done.json"

    def partial_dir(self, stage: str) -> Path:
        return self.work_dir / f".{STAGE_FOLDERS[stage]}.partial"

    @contextlib.contextmanager
    def building(self, stage: str) -> Iterator[Path]:
        """Build a stage folder in a temporary sibling; publish it only on success."""
        tmp = self.partial_dir(stage)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        self._building[stage] = tmp
        try:
            yield tmp
        except BaseException:
            self._building.pop(stage, None)
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self._building.pop(stage, None)
        replace_dir(tmp, self.final_stage_dir(stage))

    def clean_partials(self) -> None:
        """Remove temporary folders left by an interrupted run (called under the lock)."""
        for name in (*STAGE_FOLDERS.values(), self.result_dir.name):
            for leftover in (self.work_dir / f".{name}.partial", self.work_dir / f".{name}.old"):
                if leftover.exists():
                    shutil.rmtree(leftover, ignore_errors=True)

    # ------------------------------------------------------------------ 01_frames
    @property
    def frames_dir(self) -> Path:
        return self.stage_dir("frames") / "images"

    def frame_path(self, index: int) -> Path:
        return self.frames_dir / frame_name(index)

    def frame_paths(self) -> list[Path]:
        return frame_files(self.frames_dir)

    @property
    def marker_frames_dir(self) -> Path:
        """Further sharp video frames (grey) that only stage C reads (``frames.marker_frames``)."""
        return self.stage_dir("frames") / "marker_frames"

    def marker_frame_path(self, index: int) -> Path:
        return self.marker_frames_dir / frame_name(index)

    def marker_frame_paths(self) -> list[Path]:
        return frame_files(self.marker_frames_dir)

    @property
    def frames_camera(self) -> Path:
        """Intrinsics of the frames as written (camera.yaml scaled to their size), JSON."""
        return self.stage_dir("frames") / "camera.json"

    def save_frames_camera(self, camera: CameraIntrinsics) -> None:
        write_json(self.frames_camera, camera.to_yaml_dict())

    def load_frames_camera(self) -> CameraIntrinsics | None:
        """The frames' intrinsics (camera.yaml scaled to the frames), None before stage A
        wrote them; a damaged file is an error that says to rerun stage A."""
        path = self.frames_camera
        if not path.is_file():
            return None
        try:
            return from_dict(CameraIntrinsics, read_json(path), str(path))
        except (OSError, ValueError, ConfigError) as exc:
            raise StageError("frames", f"cannot read the frames' intrinsics {path}: "
                             f"{getattr(exc, 'message', exc)}",
                             "rerun the frames stage (--from frames --force)") from exc

    def save_frame(self, index: int, image: np.ndarray) -> None:
        write_image(self.frame_path(index), image)

    def save_marker_frame(self, index: int, grey: np.ndarray) -> None:
        write_image(self.marker_frame_path(index), grey)

    @property
    def frames_report(self) -> Path:
        return self.stage_dir("frames") / "report.json"

    @property
    def frames_plot(self) -> Path:
        return self.stage_dir("frames") / "sharpness.png"

    # ------------------------------------------------------------------ 02_masks
    @property
    def masks_dir(self) -> Path:
        """One mask per frame, named like the frame (255 = object, 0 = ignore)."""
        return self.stage_dir("masks") / "masks"

    def mask_path(self, frame: Path | str) -> Path:
        return self.masks_dir / Path(frame).name

    def save_mask(self, frame: Path | str, mask: np.ndarray) -> None:
        write_image(self.mask_path(frame), mask)

    @property
    def masks_report(self) -> Path:
        return self.stage_dir("masks") / "report.json"

    @property
    def masks_contact_sheet(self) -> Path:
        return self.stage_dir("masks") / "contact_sheet.jpg"

    # ------------------------------------------------------------------ 03_markers
    @property
    def marker_map(self) -> Path:
        return self.stage_dir("markers") / "map.json"

    @property
    def marker_cameras(self) -> Path:
        return self.stage_dir("markers") / "cameras.json"

    @property
    def marker_observations(self) -> Path:
        return self.stage_dir("markers") / "observations.json"

    def save_marker_map(self, record: MarkerMapRecord) -> None:
        write_json(self.marker_map, {
            "size_mm": record.size_mm,
            "markers": {str(i): {"corners_mm": tag.corners_mm.round(5).tolist(),
                                 "R": tag.R.round(9).tolist(), "t": tag.t.round(5).tolist()}
                        for i, tag in sorted(record.tags.items())}})

    def load_marker_map(self) -> MarkerMapRecord:
        data = self._read_output("markers", self.marker_map)
        try:
            tags = {int(k): TagPose(np.asarray(v["corners_mm"], np.float64).reshape(4, 3),
                                    np.asarray(v["R"], np.float64).reshape(3, 3),
                                    np.asarray(v["t"], np.float64).reshape(3))
                    for k, v in data["markers"].items()}
            return MarkerMapRecord(float(data["size_mm"]), tags)
        except (KeyError, TypeError, ValueError) as exc:
            raise _damaged("markers", self.marker_map, exc) from exc

    def save_marker_poses(self, poses: dict[str, MarkerPose]) -> None:
        write_json(self.marker_cameras, {"frames": {
            name: {"R": p.R.round(9).tolist(), "t": p.t.round(5).tolist(), "n_tags": p.n_tags,
                   "rms_px": round(p.rms_px, 4), "edge_sigma_px": round(p.edge_sigma_px, 4)}
            for name, p in sorted(poses.items())}})

    def load_marker_poses(self) -> dict[str, MarkerPose]:
        """Frame name -> marker-map pose (frames without markers are absent)."""
        data = self._read_output("markers", self.marker_cameras)
        try:
            return {name: MarkerPose(np.asarray(e["R"], np.float64).reshape(3, 3),
                                     np.asarray(e["t"], np.float64).reshape(3),
                                     int(e.get("n_tags", 0)), float(e.get("rms_px", 0.0)),
                                     float(e.get("edge_sigma_px", 0.0)))
                    for name, e in data["frames"].items()}
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise _damaged("markers", self.marker_cameras, exc) from exc

    def save_marker_observations(self, observations: MarkerObservations) -> None:
        write_json(self.marker_observations, {"frames": {
            name: {str(i): {"corners_px": np.asarray(o.corners_px, np.float64).round(4).tolist(),
                            "sigma_px": round(float(o.sigma_px), 4)}
                   for i, o in sorted(tags.items())}
            for name, tags in sorted(observations.items()) if tags}})

    def load_marker_observations(self) -> dict[str, dict[int, np.ndarray]]:
        """Frame name -> tag id -> 4x2 corners (pinhole pixels, OpenCV convention, ArUco
        order) that the marker map was solved from."""
        data = self._read_output("markers", self.marker_observations)
        try:
            return {name: {int(i): np.asarray(v["corners_px"], np.float64).reshape(4, 2)
                           for i, v in tags.items()} for name, tags in data["frames"].items()}
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise _damaged("markers", self.marker_observations, exc) from exc

    def has_marker_map(self) -> bool:
        return self.marker_map.is_file() and self.marker_cameras.is_file()

    @property
    def markers_report(self) -> Path:
        return self.stage_dir("markers") / "report.json"

    @property
    def markers_plot(self) -> Path:
        return self.stage_dir("markers") / "map.png"

    # ------------------------------------------------------------------ 04_sfm
    @property
    def sfm_database(self) -> Path:
        return self.stage_dir("sfm") / "database.db"

    @property
    def sfm_model_dir(self) -> Path:
        """The aligned COLMAP model (marker frame, mm)."""
        return self.stage_dir("sfm") / "model"

    @property
    def sfm_images_dir(self) -> Path:
        """Undistorted images the COLMAP model refers to (PINHOLE camera)."""
        return self.stage_dir("sfm") / "images"

    @property
    def sfm_masks_dir(self) -> Path:
        """Masks matching ``sfm_images_dir`` (same names, 255 = object)."""
        return self.stage_dir("sfm") / "masks"

    def save_sfm_model(self, rec: pycolmap.Reconstruction) -> None:
        """The aligned model: binary, text and its sparse points as PLY."""
        self.sfm_model_dir.mkdir(parents=True, exist_ok=True)
        self.sfm_model_txt_dir.mkdir(parents=True, exist_ok=True)
        rec.write_binary(str(self.sfm_model_dir))
        rec.write_text(str(self.sfm_model_txt_dir))
        rec.export_PLY(str(self.sfm_points))

    def load_sfm_model(self) -> pycolmap.Reconstruction:
        import pycolmap

        if not self.sfm_model_dir.is_dir():
            raise InputError(f"no SfM model at {self.sfm_model_dir}",
                             "run the sfm stage first (--from sfm)")
        return pycolmap.Reconstruction(str(self.sfm_model_dir))

    @property
    def sfm_report(self) -> Path:
        return self.stage_dir("sfm") / "report.json"

    @property
    def sfm_model_txt_dir(self) -> Path:
        """The same model as ``sfm_model_dir``, in COLMAP's text format."""
        return self.stage_dir("sfm") / "model_txt"

    @property
    def sfm_points(self) -> Path:
        """Sparse points of the aligned model (PLY, marker frame, mm)."""
        return self.stage_dir("sfm") / "points.ply"

    @property
    def sfm_plot(self) -> Path:
        """Camera trajectory and sparse points in 3-D."""
        return self.stage_dir("sfm") / "cameras.png"

    @property
    def sfm_pairs(self) -> Path:
        """Image pairs matched by the pose-based matcher."""
        return self.stage_dir("sfm") / "pairs.txt"

    # ------------------------------------------------------------------ 05_dense
    @property
    def dense_points(self) -> Path:
        return self.stage_dir("dense") / "points.ply"

    @property
    def dense_mesh(self) -> Path:
        return self.stage_dir("dense") / "mesh.ply"

    def save_dense_points(self, points: np.ndarray, colors: np.ndarray | None = None) -> None:
        import trimesh

        with atomic_path(self.dense_points) as tmp:
            trimesh.PointCloud(points, colors=colors).export(str(tmp), file_type="ply")

    def save_dense_mesh(self, mesh: trimesh.Trimesh) -> None:
        from limbscan.meshio import write_mesh

        write_mesh(mesh, self.dense_mesh)

    def load_dense_mesh(self) -> trimesh.Trimesh:
        return self._load_mesh("dense", self.dense_mesh)

    @property
    def dense_report(self) -> Path:
        return self.stage_dir("dense") / "report.json"

    @property
    def dense_previews_dir(self) -> Path:
        return self.stage_dir("dense") / "previews"

    # ------------------------------------------------------------------ 06_mesh
    @property
    def smooth_mesh(self) -> Path:
        return self.stage_dir("smooth") / "limb.ply"

    def save_limb_mesh(self, mesh: trimesh.Trimesh) -> None:
        from limbscan.meshio import write_mesh

        write_mesh(mesh, self.smooth_mesh)

    def load_limb_mesh(self) -> trimesh.Trimesh:
        return self._load_mesh("smooth", self.smooth_mesh)

    @property
    def smooth_report(self) -> Path:
        return self.stage_dir("smooth") / "report.json"

    # ------------------------------------------------------------------ 07_measure
    @property
    def measurements_json(self) -> Path:
        return self.stage_dir("measure") / "measurements.json"

    @property
    def measurements_csv(self) -> Path:
        return self.stage_dir("measure") / "measurements.csv"

    def save_measurements(self, document: dict[str, Any], csv_text: str) -> None:
        write_json(self.measurements_json, document)
        write_text(self.measurements_csv, csv_text)

    def save_result_mesh(self, name: str, mesh: trimesh.Trimesh) -> None:
        """A mesh for ``result/`` (one of :data:`RESULT_FILES`), written into the measure
        stage's folder; the runner publishes it when the stage is done."""
        from limbscan.meshio import write_mesh

        if name not in RESULT_FILES:
            raise ValueError(f"{name} is not a published result")
        write_mesh(mesh, self.stage_dir("measure") / name)

    def save_aop(self, text: str) -> None:
        """``limb.aop`` (AOP text) for ``result/``, written into the measure stage's folder."""
        write_text(self.stage_dir("measure") / RESULT_AOP, text)

    def load_measurements(self) -> dict[str, Any] | None:
        """The published ``result/measurements.json`` (None before the measure stage ran)."""
        return read_json_dict(self.result_file("measurements.json"))

    @property
    def measure_report(self) -> Path:
        return self.stage_dir("measure") / "report.json"

    @property
    def measure_plot(self) -> Path:
        return self.stage_dir("measure") / "slices.png"

    # ------------------------------------------------------------------ result/
    def result_file(self, name: str) -> Path:
        """A published result (``limb.ply``, ``limb.stl``, ``limb.obj``, ``measurements.json``)."""
        return self.result_dir / name

    def publish_results(self) -> None:
        """Replace ``result/`` by the measure stage's published files (hard links), at once."""
        src = self.final_stage_dir("measure")
        tmp = self.work_dir / ".result.partial"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        for name in RESULT_FILES:
            if (src / name).is_file():
                _link_or_copy(src / name, tmp / name)
        replace_dir(tmp, self.result_dir)

    def clear_results(self) -> None:
        """Empty ``result/`` (its figures no longer match the stages)."""
        if self.result_dir.exists():
            shutil.rmtree(self.result_dir)
        self.result_dir.mkdir(parents=True, exist_ok=True)

    def save_plot(self, path: Path, png: bytes) -> None:
        write_bytes(path, png)

    # ------------------------------------------------------------------ reading helpers
    def _read_output(self, stage: str, path: Path) -> dict[str, Any]:
        """A JSON object another stage wrote; missing or damaged: rerun that stage."""
        if not path.is_file():
            raise StageError(stage, f"its output {path} is missing",
                             f"rerun the {stage} stage (--from {stage})")
        data = read_json_dict(path)
        if data is None:
            raise _damaged(stage, path, ValueError("not a JSON object"))
        return data

    def _load_mesh(self, stage: str, path: Path) -> trimesh.Trimesh:
        from limbscan.meshio import load_mesh

        if not path.is_file():
            raise StageError(stage, f"its mesh {path} is missing",
                             f"rerun the {stage} stage (--from {stage})")
        try:
            return load_mesh(path)
        except InputError as exc:
            raise StageError(stage, exc.message,
                             f"rerun the {stage} stage (--from {stage} --force)") from exc


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _damaged(stage: str, path: Path, exc: Exception) -> StageError:
    return StageError(stage, f"its output {path} is damaged ({type(exc).__name__}: {exc})",
                      f"rerun the {stage} stage (--from {stage} --force)")


def frame_name(index: int) -> str:
    """Standard frame file name, keyed by the source frame index."""
    return f"frame_{index:06d}.png"


def frame_files(folder: Path) -> list[Path]:
    """The frames (:func:`frame_name`) in ``folder``, in index order."""
    return sorted(folder.glob("frame_*.png"))
