"""Joint optimisation of every tag and camera pose of a marker map, the scale check,
the re-placing of tags from all their views and the whole cleaned solve."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from limbscan.markers.dictionary import square_points
from limbscan.markers.geometry import FrameObservations, pose_matrix, project, rms, triangulate
from limbscan.markers.map import MarkerMap, _camera_from_map, build_map, marker_frame

log = logging.getLogger(__name__)


@dataclass
class Residuals:
    """Reprojection residuals (px) per (image, tag) observation, after optimisation."""

    per_observation: dict[tuple[str, int], np.ndarray]
    cost: float = 0.0
    """The optimiser's final cost (weighted, robust)."""
    evaluations: int = 0

    def noise_px(self) -> float:
        """The corner noise floor: the median observation RMS (px), robust to misdetections."""
        if not self.per_observation:
            return 0.0
        return float(np.median([rms(r) for r in self.per_observation.values()]))

    def frame_rms(self, name: str) -> float:
        r = [v for (n, _), v in self.per_observation.items() if n == name]
        return rms(np.concatenate(r)) if r else 0.0

    def tag_rms(self, tag_id: int) -> float:
        r = [v for (_, i), v in self.per_observation.items() if i == tag_id]
        return rms(np.concatenate(r)) if r else 0.0

    def overall_rms(self) -> float:
        return rms(np.concatenate(list(self.per_observation.values()))) if self.per_observation else 0.0


def optimise_map(m: MarkerMap, observations: Mapping[str, FrameObservations], K: np.ndarray,
                 loss: str = "huber", loss_scale_px: float = 1.0, max_nfev: int = 200,
                 sigmas: Mapping[str, Mapping[int, float]] | None = None, ftol: float = 1e-6,
                 ) -> tuple[MarkerMap, Residuals]:
    """Jointly refine every tag pose and every camera pose of ``m``.

    Minimises the corner reprojection error of all observations of mapped tags in
    mapped images with ``scipy.optimize.least_squares`` (trust-region reflective, a
    sparse Jacobian pattern, a robust ``loss`` of scale ``loss_scale_px``). The first
    tag of the map stays fixed (it fixes the gauge; the scale comes from the tag side).
    With ``sigmas`` (standard errors of the corners per image and tag, px) every
    observation is weighted by the inverse of its error relative to the median error,
    so precise (large, sharp, frontal) markers count more; residuals are reported in px.
    """
    cams = sorted(m.cameras)
    ref = next(iter(m.tags))
    free_tags = sorted(i for i in m.tags if i != ref)
    cam_index = {n: k for k, n in enumerate(cams)}
    tag_index = {i: k for k, i in enumerate(free_tags)}
    obs = [(n, i, c) for n in cams for i, c in sorted(observations[n].items()) if i in m.tags]
    if not obs:
        return m, Residuals({})
    o_cam = np.array([cam_index[n] for n, _, _ in obs])
    o_tag = np.array([tag_index.get(i, -1) for _, i, _ in obs])
    o_uv = np.stack([c for _, _, c in obs])  # (n_obs, 4, 2)
    if sigmas:
        s_o = np.array([sigmas.get(n, {}).get(i, np.nan) for n, i, _ in obs])
        s_o = np.where(np.isfinite(s_o), s_o, np.nanmedian(s_o) if np.isfinite(s_o).any() else 1.0)
        s_o = np.maximum(s_o, 0.03)
        o_w = (np.median(s_o) / s_o)[:, None, None]
    else:
        o_w = np.ones((len(obs), 1, 1))
    sq = square_points(m.size_mm)
    nc, nt = len(cams), len(free_tags)

    def pack() -> np.ndarray:
        x = np.zeros(6 * (nc + nt))
        for k, n in enumerate(cams):
            x[6 * k:6 * k + 3] = Rotation.from_matrix(m.cameras[n][:3, :3]).as_rotvec()
            x[6 * k + 3:6 * k + 6] = m.cameras[n][:3, 3]
        for k, i in enumerate(free_tags):
            j = 6 * (nc + k)
            x[j:j + 3] = Rotation.from_matrix(m.tags[i][:3, :3]).as_rotvec()
            x[j + 3:j + 6] = m.tags[i][:3, 3]
        return x

    T_ref = m.tags[ref]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        c = x[:6 * nc].reshape(nc, 6)
        t = x[6 * nc:].reshape(nt, 6)
        Rc = Rotation.from_rotvec(c[:, :3]).as_matrix()
        Rt = Rotation.from_rotvec(t[:, :3]).as_matrix() if nt else np.zeros((0, 3, 3))
        Rt = np.concatenate([Rt, T_ref[None, :3, :3]])  # index -1 -> reference tag
        tt = np.concatenate([t[:, 3:], T_ref[None, :3, 3]])
        return Rc, c[:, 3:], Rt, tt

    def residuals(x: np.ndarray, weighted: bool = True) -> np.ndarray:
        Rc, tc, Rt, tt = unpack(x)
        Xw = np.einsum("oij,kj->oki", Rt[o_tag], sq) + tt[o_tag][:, None, :]
        Xc = np.einsum("oij,okj->oki", Rc[o_cam], Xw) + tc[o_cam][:, None, :]
        z = np.maximum(Xc[..., 2], 1e-6)
        u = K[0, 0] * Xc[..., 0] / z + K[0, 2]
        v = K[1, 1] * Xc[..., 1] / z + K[1, 2]
        r = np.stack([u, v], axis=-1) - o_uv
        return (r * o_w if weighted else r).ravel()

    sparsity = lil_matrix((8 * len(obs), 6 * (nc + nt)), dtype=np.int8)
    for k in range(len(obs)):
        rows = slice(8 * k, 8 * k + 8)
        sparsity[rows, 6 * o_cam[k]:6 * o_cam[k] + 6] = 1
        if o_tag[k] >= 0:
            j = 6 * (nc + o_tag[k])
            sparsity[rows, j:j + 6] = 1
    # tight LSMR tolerances: with the defaults the inexact trust-region steps need
    # hundreds of iterations on maps of ~30 tags and ~40 images. ftol 1e-6: the map is
    # final within ~30 evaluations; the trust region then creeps (200 evaluations, cost
    # -0.006 %, corners moved < 0.001 mm on a 32-tag, 130-image `ci` map)
    result = least_squares(residuals, pack(), jac="2-point", jac_sparsity=sparsity.tocsr(),
                           loss=loss, f_scale=loss_scale_px, x_scale="jac", method="trf",
                           tr_solver="lsmr", tr_options={"atol": 1e-12, "btol": 1e-12},
                           max_nfev=max_nfev, xtol=1e-10, ftol=ftol)
    log.debug("marker map optimisation: %s, cost %.4g -> %.4g, %d evaluations",
              result.message, 0.5 * np.sum(residuals(pack()) ** 2), result.cost, result.nfev)
    Rc, tc, Rt, tt = unpack(result.x)
    new = MarkerMap(m.size_mm,
                    {ref: T_ref.copy(), **{i: pose_matrix(Rt[k], tt[k]) for i, k in tag_index.items()}},
                    {n: pose_matrix(Rc[k], tc[k]) for n, k in cam_index.items()})
    r = residuals(result.x, weighted=False).reshape(len(obs), 4, 2)
    return new, Residuals({(n, i): r[k] for k, (n, i, _) in enumerate(obs)}, float(result.cost),
                          int(result.nfev))


LOSS_SCHEDULE = (8.0, 1.0)
"""Robust-loss scales (multiples of ``loss_scale_px``) of successive optimisations: a wide
scale first (nearly least squares: every observation pulls, so a poor start cannot settle
in a bent minimum where many good observations sit in the loss's flat tail), then the
stage's own scale."""


def optimise_converged(m: MarkerMap, observations: Mapping[str, FrameObservations], K: np.ndarray,
                       loss: str = "huber", loss_scale_px: float = 1.0,
                       sigmas: Mapping[str, Mapping[int, float]] | None = None,
                       schedule: Sequence[float] = LOSS_SCHEDULE, max_restarts: int = 3,
                       ) -> tuple[MarkerMap, Residuals]:
    """:func:`optimise_map` through the loss ``schedule``, each scale restarted while a
    restart lowers the cost by more than 0.1 % (a trust-region solve can stop early on a
    plateau, at 10x the cost of the converged map on real photographs: a fresh trust
    region shows it by falling further; below 0.1 % it only creeps)."""
    res = Residuals({})
    for factor in schedule if loss != "linear" else (1.0,):
        previous = np.inf
        for _ in range(max_restarts):
            # short solves: a fresh trust region moves further than a long creep
            m, res = optimise_map(m, observations, K, loss, factor * loss_scale_px, max_nfev=60,
                                  sigmas=sigmas, ftol=1e-5)
            if res.cost >= previous * (1 - 1e-3):
                break
            previous = res.cost
    return m, res


def free_side_lengths(m: MarkerMap, observations: Mapping[str, FrameObservations], K: np.ndarray,
                      ) -> dict[int, float]:
    """Mean side length (mm) of every tag whose corners are triangulated freely from the
    optimised cameras (no square constraint): a check of the scale's consistency."""
    out: dict[int, float] = {}
    for i in sorted(m.tags):
        views = [(m.cameras[n], observations[n][i]) for n in m.cameras if i in observations[n]]
        if len(views) < 2:
            continue
        P = np.stack([triangulate(K, [v[0] for v in views], np.stack([v[1][k] for v in views]))
                      for k in range(4)])
        out[i] = float(np.mean(np.linalg.norm(P - np.roll(P, -1, axis=0), axis=1)))
    return out


def _fit_square(P: np.ndarray, size_mm: float) -> np.ndarray:
    """Pose (4x4, tag -> map) of the square of side ``size_mm`` nearest the 4 points
    ``P`` (rigid Kabsch fit, no scale)."""
    Q = square_points(size_mm)
    cp, cq = P.mean(axis=0), Q.mean(axis=0)
    U, _, Vt = np.linalg.svd((Q - cq).T @ (P - cp))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T)))])
    R = Vt.T @ D @ U.T
    return pose_matrix(R, cp - R @ cq)


def _tag_error(T_tag: np.ndarray, views: Sequence[tuple[np.ndarray, np.ndarray]], K: np.ndarray,
               size_mm: float) -> float:
    """Reprojection RMS (px) of a tag at pose ``T_tag`` in the (camera pose, corners) views."""
    obj = (T_tag @ np.c_[square_points(size_mm), np.ones(4)].T).T[:, :3]
    return rms(np.concatenate([project(K, Tc, obj) - uv for Tc, uv in views]))


def retriangulate_tags(m: MarkerMap, observations: Mapping[str, FrameObservations],
                       K: np.ndarray, passes: int = 2) -> int:
    """Re-place every tag from all the registered images that see it.

    :func:`build_map` places a tag from the first image that shows it, so a small or
    oblique tag can start millimetres off (its single-view pose is poorly determined
    along the viewing ray), far enough for the robust bundle adjustment to treat its
    good observations as outliers. Here its corners are triangulated (DLT) from every
    registered image, a square of the known side is fitted to them, and that pose
    replaces the first one when it reprojects better; the images are then re-registered
    on the new map. Returns the number of tags moved."""
    moved: set[int] = set()
    for _ in range(passes):
        changed = 0
        for tag_id in list(m.tags):
            views = [(m.cameras[n], t[tag_id]) for n, t in observations.items()
                     if n in m.cameras and tag_id in t]
            if len(views) < 2:
                continue
            P = np.stack([triangulate(K, [v[0] for v in views], np.stack([v[1][k] for v in views]))
                          for k in range(4)])
            if not np.all(np.isfinite(P)):
                continue
            T_new = _fit_square(P, m.size_mm)

            if _tag_error(T_new, views, K, m.size_mm) < _tag_error(m.tags[tag_id], views, K, m.size_mm):
                m.tags[tag_id] = T_new
                moved.add(tag_id)
                changed += 1
        for n, t in observations.items():
            if n in m.cameras:
                T = _camera_from_map(t, m, K)
                if T is not None:
                    m.cameras[n] = T
        if not changed:
            break
    return len(moved)


@dataclass(frozen=True)
class DroppedObservation:
    """A marker observation left out of the map, with why."""

    frame: str
    tag: int
    rms_px: float
    limit_px: float

    @property
    def reason(self) -> str:
        return f"reprojection RMS {self.rms_px:.2f} px > {self.limit_px:.2f} px (misdetection)"


@dataclass
class MapSolution:
    """A marker map in the marker frame with its residuals and what was left out."""

    map: MarkerMap
    residuals: Residuals
    rejected_frames: dict[str, str]
    dropped_observations: list[DroppedObservation]
    dropped_tags: dict[int, str]
    readmitted: int = 0
    """Observations dropped during the solve that fit the final map and were taken back."""


def observation_limits(res: Residuals, sigmas: Mapping[str, Mapping[int, float]] | None,
                       floor_px: float, noise_factor: float) -> dict[tuple[str, int], float]:
    """The misdetection limit (px) of every observation: ``noise_factor`` times the RMS
    expected of it (the map's noise floor, scaled by the standard error of its corners
    relative to the median one: small or blurred markers are noisier), never below
    ``floor_px``."""
    noise = res.noise_px()
    keys = list(res.per_observation)
    s = np.array([(sigmas or {}).get(n, {}).get(i, np.nan) for n, i in keys], float)
    med = float(np.nanmedian(s)) if np.isfinite(s).any() else np.nan
    rel = np.where(np.isfinite(s) & (med > 0), s / med, 1.0) if np.isfinite(med) else np.ones(len(keys))
    return {k: max(floor_px, noise_factor * noise * float(r)) for k, r in zip(keys, rel, strict=True)}


def _observation_rms(m: MarkerMap, K: np.ndarray, name: str, tag: int, corners: np.ndarray) -> float:
    return rms(project(K, m.cameras[name], m.tag_corners(tag)) - corners)


def _log_dropped(dropped: Sequence[DroppedObservation], readmitted: int, total: int) -> None:
    if not dropped and not readmitted:
        return
    shown = ", ".join(f"{d.frame} tag {d.tag} ({d.rms_px:.2f} > {d.limit_px:.2f} px)" for d in dropped[:8])
    more = f" and {len(dropped) - 8} more" if len(dropped) > 8 else ""
    log.info("marker map: %d of %d observations left out as misdetections (reprojection RMS over "
             "their limit)%s%s; %d taken back after they fitted the final map",
             len(dropped), total, f": {shown}" if dropped else "", more, readmitted)


def solve_map(observations: Mapping[str, FrameObservations], K: np.ndarray, size_mm: float,
              loss: str = "huber", loss_scale_px: float = 1.0, max_observation_rms_px: float = 2.0,
              max_frame_rms_px: float = 3.0, min_tag_frames: int = 2,
              sigmas: Mapping[str, Mapping[int, float]] | None = None,
              outlier_noise_factor: float = 5.0, seed: str | None = None) -> MapSolution:
    """Build, optimise and clean a marker map, expressed in the marker frame.

    Tags seen in fewer than ``min_tag_frames`` images are left out. The map is optimised
    to convergence through a robust-loss schedule (:func:`optimise_converged`); then
    observations above their limit (:func:`observation_limits`: ``outlier_noise_factor``
    times the noise expected of them, at least ``max_observation_rms_px``) are dropped a
    round at a time, the worst first, re-optimising after each round; dropped
    observations that fit the final map within their limit are taken back; then images
    above ``max(max_frame_rms_px, outlier_noise_factor x noise)`` are rejected. Every
    observation left out is logged and listed with its reason. ``seed``: the image the
    map is started from (default: the one seeing most tags).
    """
    counts: dict[int, int] = {}
    for tags in observations.values():
        for i in tags:
            counts[i] = counts.get(i, 0) + 1
    dropped_tags = {i: f"seen in {c} image(s) only" for i, c in counts.items() if c < min_tag_frames}
    if dropped_tags:
        log.info("marker map: %d tag(s) seen in %s only left out (%d observations): %s", len(dropped_tags),
                 "one image" if min_tag_frames == 2 else f"fewer than {min_tag_frames} images",
                 sum(counts[i] for i in dropped_tags), ", ".join(str(i) for i in sorted(dropped_tags)[:20]))
    obs = {n: {i: c for i, c in t.items() if i not in dropped_tags} for n, t in observations.items()}
    rejected: dict[str, str] = {n: "no usable markers" for n, t in obs.items() if not t}
    obs = {n: t for n, t in obs.items() if t}
    m = build_map(obs, K, size_mm, seed=seed)
    retriangulate_tags(m, obs, K)
    for n in obs:
        if n not in m.cameras:
            rejected[n] = "could not be registered to the map"
            log.info("marker map: frame %s left out: its %d tag(s) could not register it to the map",
                     n, len(obs[n]))
    m, res = optimise_converged(m, obs, K, loss, loss_scale_px, sigmas=sigmas)
    total = len(res.per_observation)
    dropped: dict[tuple[str, int], DroppedObservation] = {}
    removed: dict[tuple[str, int], np.ndarray] = {}
    for _ in range(5):
        limits = observation_limits(res, sigmas, max_observation_rms_px, outlier_noise_factor)
        errors = {k: rms(r) for k, r in res.per_observation.items()}
        bad = sorted((k for k, e in errors.items() if e > limits[k]), key=lambda k: -errors[k] / limits[k])
        if not bad:
            break
        # the worst half of this round (at least one): a gross misdetection can push the
        # residuals of good observations of the same image over their limit
        for k in bad[:max(1, (len(bad) + 1) // 2)]:
            dropped[k] = DroppedObservation(k[0], k[1], errors[k], limits[k])
            removed[k] = obs[k[0]].pop(k[1])
        for n in [n for n in m.cameras if not any(i in m.tags for i in obs[n])]:
            rejected[n] = "all its markers were misdetections"
            del m.cameras[n]
        m, res = optimise_converged(m, obs, K, loss, loss_scale_px, sigmas=sigmas, schedule=(1.0,))
    readmitted = 0
    if dropped:
        back = [k for k in dropped if k[0] in m.cameras and k[1] in m.tags
                and _observation_rms(m, K, k[0], k[1], removed[k]) <= dropped[k].limit_px]
        for k in back:
            obs[k[0]][k[1]] = removed.pop(k)
            del dropped[k]
        readmitted = len(back)
        if back:
            m, res = optimise_converged(m, obs, K, loss, loss_scale_px, sigmas=sigmas, schedule=(1.0,))
    _log_dropped(list(dropped.values()), readmitted, total)
    frame_limit = max(max_frame_rms_px, outlier_noise_factor * res.noise_px())
    for _ in range(3):
        worst = {n: res.frame_rms(n) for n in m.cameras}
        too_high = [n for n, e in worst.items() if e > frame_limit]
        if not too_high:
            break
        for n in too_high:
            rejected[n] = f"reprojection RMS {worst[n]:.2f} px > {frame_limit:.2f} px"
            log.info("marker map: frame %s left out: %s", n, rejected[n])
            del m.cameras[n]
        if not m.cameras:
            break
        m, res = optimise_converged(m, obs, K, loss, loss_scale_px, sigmas=sigmas, schedule=(1.0,))
    if m.tags and m.cameras:
        m = m.transformed(marker_frame(m))
    return MapSolution(m, res, rejected, list(dropped.values()), dropped_tags, readmitted)
