"""The board fit on synthetic corners with a known truth: accuracy, held-out error,
robust outlier flags, and the honesty of the emcee intervals."""

from __future__ import annotations

import numpy as np
import pytest

from measure.mapping.board.fit import (
    BoardData,
    fit_intrinsics,
    heldout,
    pose_from_rays,
    project_board,
    sample_posterior,
)
from measure.model import CameraModel

TRUTH = np.array([209.0, 0.52, 383.3, 240.2])       # f_px, α, cx, cy (a Fisheye2-like lens)
FRAME = (748, 480)
CIRCLE = (383.0, 240.0, 290.0)
NOISE_PX = 0.2


def _corners(seed, *, n_views=8, noise=NOISE_PX, n_out=0, truth=TRUTH):
    rng = np.random.default_rng(seed)
    j, i = np.divmod(np.arange(48), 8)
    obj = np.c_[(i - 3.5) * 30.0, (j - 2.5) * 30.0, np.zeros(48)]
    poses = []
    while len(poses) < n_views:
        ang, az, d = rng.uniform(0, 1.2), rng.uniform(0, 2 * np.pi), rng.uniform(200, 400)
        pose = np.r_[rng.normal(0, 0.5, 3),
                     d * np.array([np.sin(ang) * np.cos(az), np.sin(ang) * np.sin(az) * 0.6,
                                   np.cos(ang)])]
        xy, _ = project_board(truth, pose[None], obj, np.zeros(48, int))
        if np.all((xy > 2) & (xy < np.array(FRAME) - 2)):
            poses.append(pose)
    poses = np.array(poses)
    o = np.vstack([obj] * n_views)
    view = np.repeat(np.arange(n_views), 48)
    xy, theta = project_board(truth, poses, o, view)
    xy = xy + rng.normal(0, noise, xy.shape)
    bad = rng.choice(len(xy), n_out, replace=False)
    xy[bad] += rng.choice([-1, 1], (n_out, 2)) * rng.uniform(4, 10, (n_out, 2))
    return BoardData(xy, np.full(len(xy), 0.05), o, view, n_views, FRAME), bad, theta


def test_pose_from_rays_recovers_a_pose_beyond_90_degrees():
    cam = CameraModel(0.0, 0.0, 0.0, 100.0, 0.4)
    j, i = np.divmod(np.arange(12), 4)
    obj = np.c_[i * 30.0, j * 30.0, np.zeros(12)]
    rv = np.array([0.1, 1.9, 0.2])      # board to the side and a little behind the camera
    import cv2

    rot = cv2.Rodrigues(rv)[0]
    t = np.array([300.0, 10.0, -40.0])
    xc = obj @ rot.T + t
    assert np.degrees(np.arctan2(np.hypot(xc[:, 0], xc[:, 1]), xc[:, 2])).max() > 95
    rays = cam.directions(*cam.project(xc / np.linalg.norm(xc, axis=1)[:, None]).T)
    pose = pose_from_rays(rays, obj)
    np.testing.assert_allclose(pose[3:], t, atol=1e-6)
    np.testing.assert_allclose(cv2.Rodrigues(pose[:3])[0], rot, atol=1e-8)


def test_least_squares_recovers_the_truth_and_flags_outliers():
    data, bad, _ = _corners(3, n_out=4)
    fit = fit_intrinsics(data, circle=CIRCLE)
    assert abs(fit.intrinsics[1] - TRUTH[1]) < 0.01
    assert abs(fit.intrinsics[0] / TRUTH[0] - 1) < 0.005
    res = np.hypot(*fit.residual_px.T)
    good = np.setdiff1d(np.arange(len(res)), bad)
    assert np.sqrt(np.mean(res[good] ** 2)) < 1.6 * NOISE_PX * np.sqrt(2)
    assert np.all(res[bad] > 3.0)                    # not absorbed by the robust fit
    ho = heldout(data, fit)
    ho_rms = np.sqrt(np.mean(np.sum(ho[good] ** 2, axis=1)))
    train_rms = np.sqrt(np.mean(res[good] ** 2))
    assert train_rms < ho_rms < 1.5 * train_rms


def _covered(seed, **kw):
    data, bad, _ = _corners(seed, n_views=6, n_out=2)
    fit = fit_intrinsics(data, circle=CIRCLE)
    post = sample_posterior(data, fit, seed=seed, **kw)
    lo, hi = np.quantile(post.samples[:, :4], [0.025, 0.975], axis=0)
    flagged = np.flatnonzero(post.outlier_probability > 0.5)
    return (lo <= TRUTH) & (hi >= TRUTH), set(flagged) == set(bad), post


def test_posterior_holds_the_truth_and_finds_the_outliers():
    """A fast few-seed check; the full coverage is test_board_posterior_coverage (slow)."""
    hits = []
    for seed in (11, 12, 13):
        hit, found, post = _covered(seed, min_tau_multiple=20, max_steps=1200)
        assert found, f"seed {seed}: outliers not flagged exactly"
        assert post.converged or post.n_steps >= 1200
        hits.append(hit)
    assert np.mean(hits) >= 0.75                    # 12 intervals; 95 % each


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_board_posterior_coverage():
    """95 % intervals of f, α, cx, cy hold the truth in 90–99 % of 30 seeded cases."""
    hits = np.array([_covered(seed, min_tau_multiple=20, max_steps=2000)[0]
                     for seed in range(100, 130)])
    rate = hits.mean()
    assert 0.90 <= rate <= 0.99, f"coverage {rate:.3f} per parameter {hits.mean(axis=0)}"
