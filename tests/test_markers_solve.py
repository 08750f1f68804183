"""The marker map solve on corner observations made directly (no rendering): the real
camera's failure reproduced, a map that used to settle bent.

Real photos of a ChArUco board (markers of 3.2 mm, ~84 px at f = 2840 px, 105 mm away,
views tilted 14-21 degrees) once gave a map bent by 1.1 mm and 1.3 % of scale: the first
optimisation stopped early at ten times the converged cost and about 200 good observations
were then dropped as misdetections. The same geometry here, with 0.15 px corner noise and
5 % misdetections (3 px): the old solve (one optimisation, a hard 2 px drop) bent this map
by 1.15 mm (+0.21 % of scale, 249 observations dropped)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from limbscan.markers.dictionary import square_points
from limbscan.markers.geometry import FrameObservations, pose_matrix, project
from limbscan.markers.map import MarkerMap
from limbscan.markers.optimise import solve_map
from limbscan.markers.solve import planarity_rms_mm

SIZE = 3.2
W, H = 1280, 1024


Scene = tuple[dict[str, FrameObservations], np.ndarray, dict[int, np.ndarray], set[tuple[str, int]]]


def board_scene(seed: int, n_views: int = 14, grid: int = 10, noise_px: float = 0.15,
                outliers: float = 0.05) -> Scene:
    """Observations of a flat grid of tags by a long-focus camera close to it."""
    rng = np.random.default_rng(seed)
    K = np.array([[2840.0, 0, W / 2], [0, 2840.0, H / 2], [0, 0, 1.0]])
    tags = {r * grid + c: pose_matrix(np.eye(3), np.array([c * 8.0 + (4.0 if r % 2 else 0.0), r * 8.0, 0.0]))
            for r in range(grid) for c in range(grid)}
    centre = np.array([4.0 * grid, 4.0 * grid, 0.0])
    obs: dict[str, FrameObservations] = {}
    bad: set[tuple[str, int]] = set()
    for v in range(n_views):
        az, el = rng.uniform(0, 2 * np.pi), np.deg2rad(90 - rng.uniform(14, 21))
        aim = centre + np.array([rng.uniform(-15, 15), rng.uniform(-15, 15), 0.0])
        C = aim + 105.0 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        z = (aim - C) / np.linalg.norm(aim - C)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        rng.uniform(0, 360)  # (a draw the scene's seeds were chosen with)
        roll = Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix()
        R = roll @ np.stack([x, np.cross(z, x), z])
        T = pose_matrix(R, -R @ C)
        name = f"view_{v:02d}"
        obs[name] = {}
        for i, Tt in tags.items():
            uv = project(K, T, square_points(SIZE) @ Tt[:3, :3].T + Tt[:3, 3])
            if np.all((uv > 5) & (uv < [W - 5, H - 5])):
                uv = uv + rng.normal(0, noise_px, uv.shape)
                if rng.random() < outliers:
                    uv = uv + rng.normal(0, 3.0, uv.shape)
                    bad.add((name, i))
                obs[name][i] = uv
    return obs, K, tags, bad


def similarity_scale_error(sol_map: MarkerMap, tags: dict[int, np.ndarray]) -> float:
    ids = sorted(set(sol_map.tags) & set(tags))
    est = np.concatenate([sol_map.tag_corners(i) for i in ids])
    ref = np.concatenate([square_points(SIZE) @ tags[i][:3, :3].T + tags[i][:3, 3] for i in ids])
    ec, rc = est - est.mean(0), ref - ref.mean(0)
    return float(np.linalg.svd(ec.T @ rc, compute_uv=False).sum() / np.sum(ec * ec) - 1)


def test_long_focus_board_map_does_not_settle_bent(caplog: pytest.LogCaptureFixture) -> None:
    obs, K, tags, bad = board_scene(5)
    with caplog.at_level(logging.INFO, logger="limbscan.markers.optimise"):
        sol = solve_map(obs, K, SIZE)
    assert planarity_rms_mm(sol.map) < 0.03
    assert abs(similarity_scale_error(sol.map, tags)) < 2e-4
    dropped = {(d.frame, d.tag) for d in sol.dropped_observations}
    # the misdetections go, the good observations stay (the old solve dropped 249 of them)
    assert len(dropped) <= 1.2 * len(bad) + 3 and len(dropped - bad) <= 5
    assert all("misdetection" in d.reason and d.rms_px > d.limit_px for d in sol.dropped_observations)
    logged = [r.getMessage() for r in caplog.records if "left out as misdetections" in r.getMessage()]
    assert len(logged) == 1 and logged[0].startswith(f"marker map: {len(dropped)} of ")
    # tags seen in one image only cannot be placed: said too, with how many observations
    once = [r.getMessage() for r in caplog.records if "seen in one image only" in r.getMessage()]
    assert len(once) == (1 if sol.dropped_tags else 0)
