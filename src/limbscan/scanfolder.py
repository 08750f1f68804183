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
import shutil
from collections.abc import Iterator
from pathlib import Path

from limbscan.errors import InputError
from limbscan.fileio import replace_dir

STAGE_FOLDERS: dict[str, str] = {
    "frames": "01_frames",
    "masks": "02_masks",
    "markers": "03_markers",
    "sfm": "04_sfm",
    "dense": "05_dense",
    "smooth": "06_mesh",
    "measure": "07_measure",
}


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
        """Remove temporary folders left by an interrupted run."""
        for name in STAGE_FOLDERS.values():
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


def frame_name(index: int) -> str:
    """Standard frame file name, keyed by the source frame index."""
    return f"frame_{index:06d}.png"


def frame_files(folder: Path) -> list[Path]:
    """The frames (:func:`frame_name`) in ``folder``, in index order."""
    return sorted(folder.glob("frame_*.png"))
