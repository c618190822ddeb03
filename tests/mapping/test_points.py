"""The mapping from points at known directions (stars): reading, model, fit, coverage."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose

from measure.errors import MeasureError, PointsError
from measure.mapping.points import (
    PARAM_NAMES,
    fit_equidistant_reference,
    fit_points,
    point_directions,
    project_directions,
    read_points_csv,
    rotation_world_to_camera,
)
from measure.mapping.starfield import star_field
from measure.model import CameraModel
from measure.results import dumps_json

PITCH_MM = 0.0084          # Sony A7S, as the real all-sky camera
FRAME_PX = 2832
F_MM = 8.0
ALPHA_TOL = 0.005          # issue 8: α within 0.005
F_REL_TOL = 0.003          # issue 8: f within 0.3 %
TILT_TOL_DEG = 0.5
CENTRE_TOL_PX = 3.0

# (α, tilt°, mirrored, seed): the fields of the default run
CASES = {
    "zenith": (0.5, 2.0, False, 11),
    "tilted-mirrored": (-0.3, 25.0, True, 12),
    "steep": (0.8, 10.0, False, 13),
}


def _field(alpha, tilt, mirrored, seed, **kw):
    return star_field(n=40, f_mm=F_MM, alpha=alpha, pixel_pitch_mm=PITCH_MM, width_px=FRAME_PX,
                      height_px=FRAME_PX, tilt_deg=tilt, centre_offset_px=(12.0, -7.0),
                      noise_px=0.5, n_wrong=3, mirrored=mirrored, seed=seed, **kw)


@pytest.fixture(scope="module")
def fits():
    """Each case rendered and fitted once: {case: (table, truth, posterior)}."""
    out = {}
    for name, (alpha, tilt, mirrored, seed) in CASES.items():
        table, truth = _field(alpha, tilt, mirrored, seed)
        before = table.copy()
        post = fit_points(table, pixel_pitch_mm=PITCH_MM, width_px=FRAME_PX,
                          height_px=FRAME_PX, seed=seed)
        pd.testing.assert_frame_equal(table, before)  # input never modified
        out[name] = (table, truth, post)
    return out


# ------------------------------------------------------------------ reading
def _write(tmp_path, text, name="stars.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = "name,x_px,y_px,azimuth_deg,altitude_deg\n" + "".join(
    f"s{i},{100 + i},{200 + 2 * i},{30 * i},{10 + 5 * i}\n" for i in range(7))


def test_read_points_csv_good(tmp_path):
    t = read_points_csv(_write(tmp_path, GOOD))
    assert list(t.columns) == ["name", "x_px", "y_px", "azimuth_deg", "altitude_deg"]
    assert t["name"].tolist() == [f"s{i}" for i in range(7)]
    assert_allclose(t["y_px"], 200 + 2 * np.arange(7))


def test_read_points_csv_without_names(tmp_path):
    text = "\n".join(",".join(line.split(",")[1:]) for line in GOOD.splitlines()) + "\n"
    t = read_points_csv(_write(tmp_path, text))
    assert t["name"].tolist() == [str(i) for i in range(1, 8)]


@pytest.mark.parametrize(("text", "match"), [
    (GOOD.replace("altitude_deg", "alt"), "missing column.*altitude_deg"),
    (GOOD.replace("s3,103", "s3,abc"), "x_px of row 5 .s3. is not a finite number"),
    (GOOD.replace(",40\n", ",95\n"), "altitude_deg of row .* outside"),
    (GOOD.replace("s4", "s3"), "name 's3' appears more than once"),
    ("".join(GOOD.splitlines(keepends=True)[:5]), "4 point.*at least 6"),
    ("", "not a readable CSV"),
])
def test_read_points_csv_errors(tmp_path, text, match):
    p = _write(tmp_path, text)
    with pytest.raises(PointsError, match=match) as exc:
        read_points_csv(p)
    msg = str(exc.value)
    assert "stars.csv" in msg and "\n" not in msg
    assert isinstance(exc.value, MeasureError)


def test_read_points_csv_missing_file(tmp_path):
    with pytest.raises(PointsError, match=r"nope\.csv: point list not found"):
        read_points_csv(tmp_path / "nope.csv")


def test_fit_points_bad_arguments():
    table, _ = _field(0.5, 0.0, False, 1)
    with pytest.raises(PointsError, match="pixel_pitch_mm"):
        fit_points(table, pixel_pitch_mm=0.0)
    with pytest.raises(PointsError, match="at least 6"):
        fit_points(table.iloc[:5], pixel_pitch_mm=PITCH_MM)
    with pytest.raises(PointsError, match="width_px"):
        fit_points(table, pixel_pitch_mm=PITCH_MM, width_px=-3, height_px=10)


# ------------------------------------------------------------------ model conventions
def test_azimuth_from_north_through_east():
    assert_allclose(point_directions(0.0, 0.0), [0, 1, 0], atol=1e-15)    # north
    assert_allclose(point_directions(90.0, 0.0), [1, 0, 0], atol=1e-15)   # east
    assert_allclose(point_directions(123.0, 90.0), [0, 0, 1], atol=1e-15)  # zenith


def test_zenith_camera_sees_north_up_east_left():
    """A level camera below the sky: north at the image top, east at its left."""
    p = np.array([1000.0, 0.5, 1400.0, 1400.0, 0.0, 0.0, 0.0])
    d = point_directions([0.0, 90.0], [45.0, 45.0])
    xy, theta = project_directions(p, d, mirrored=False)
    assert xy[0, 1] < 1400 and abs(xy[0, 0] - 1400) < 1e-9     # north: up
    assert xy[1, 0] < 1400 and abs(xy[1, 1] - 1400) < 1e-9     # east: left
    assert_allclose(theta, np.radians(45.0), rtol=0, atol=1e-12)
    xm, _ = project_directions(p, d, mirrored=True)
    assert xm[1, 0] > 1400                                       # mirrored: east right


def test_projection_agrees_with_camera_model():
    """project_directions = rotation matrix + measure.model.CameraModel.project."""
    rng = np.random.default_rng(3)
    d = point_directions(rng.uniform(0, 360, 25), rng.uniform(5, 90, 25))
    for _ in range(5):
        p = np.array([950.0, rng.uniform(-0.5, 0.9), 1400 + rng.normal(0, 9),
                      1410 + rng.normal(0, 9), rng.uniform(-3, 3), rng.normal(0, 0.2),
                      rng.normal(0, 0.2)])
        rot = rotation_world_to_camera(p[4], p[5], p[6])
        assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
        cam = CameraModel(centre_x_px=p[2], centre_y_px=p[3], roll_rad=0.0, f_px=p[0],
                          alpha=p[1])
        xy, _ = project_directions(p, d, mirrored=False)
        assert_allclose(xy, cam.project(d @ rot.T), rtol=0, atol=1e-9)
        xym, _ = project_directions(p, d, mirrored=True)
        assert_allclose(xym, cam.project(d @ rot.T * [-1, 1, 1]), rtol=0, atol=1e-9)


def test_star_field_truth_is_exact_without_noise():
    table, truth = _field(0.5, 15.0, False, 5, roll_deg=30.0)
    assert len(table) == 40 and len(truth["wrong"]) == 3
    clean, tr = star_field(n=40, f_mm=F_MM, alpha=0.5, pixel_pitch_mm=PITCH_MM,
                           width_px=FRAME_PX, height_px=FRAME_PX, tilt_deg=15.0,
                           roll_deg=30.0, noise_px=0.0, n_wrong=0, seed=5)
    xy, theta = project_directions(tr["params"], point_directions(
        clean["azimuth_deg"], clean["altitude_deg"]), mirrored=False)
    assert_allclose(xy, clean[["x_px", "y_px"]].to_numpy(), rtol=0, atol=1e-6)
    assert_allclose(np.degrees(theta), tr["theta_deg"], rtol=0, atol=1e-9)
    axis = rotation_world_to_camera(*tr["params"][4:7])[2]          # camera Z in ENU
    assert_allclose(np.degrees(np.arccos(axis[2])), 15.0, atol=1e-9)
    assert (clean["altitude_deg"] >= 5.0).all()
    x, y = clean["x_px"], clean["y_px"]
    assert ((x >= 0) & (x <= FRAME_PX - 1) & (y >= 0) & (y <= FRAME_PX - 1)).all()


# ------------------------------------------------------------------ the fit
@pytest.mark.parametrize("case", list(CASES))
def test_fit_recovers_truth(fits, case):
    _, truth, post = fits[case]
    b = post.block
    assert post.converged, post.notes
    assert post.n_steps >= 50 * post.tau
    assert abs(b["alpha"]["value"] - truth["alpha"]) < ALPHA_TOL
    assert abs(b["focal_length_mm"]["value"] / truth["f_mm"] - 1) < F_REL_TOL
    assert abs(b["axis_tilt_deg"]["value"] - truth["tilt_deg"]) < TILT_TOL_DEG
    assert abs(b["centre_x_px"]["value"] - truth["centre_x_px"]) < CENTRE_TOL_PX
    assert abs(b["centre_y_px"]["value"] - truth["centre_y_px"]) < CENTRE_TOL_PX
    assert b["mirrored"] is truth["mirrored"] and post.mirrored is truth["mirrored"]
    assert post.delta_log_like_handedness > 20
    # the wrong identifications, and only they, are flagged
    assert sorted(b["outliers"]) == truth["wrong"]
    # inlier rms: 2-D noise of 0.5 px per axis is 0.71 px rms
    assert 0.5 < b["point_residual_rms_px"] < 0.95
    t = post.table
    assert t.loc[t["outlier"], "outlier_probability"].min() > 0.99
    assert t.loc[~t["outlier"], "outlier_probability"].max() < 0.5
    inl = ~t["name"].isin(truth["wrong"]).to_numpy()
    assert_allclose(t["theta_deg"][inl], truth["theta_deg"][inl], rtol=0, atol=0.2)


def test_block_and_table_follow_the_contract(fits):
    _, _, post = fits["tilted-mirrored"]
    b = post.block
    json.loads(dumps_json(b))   # finite and serialisable
    for key in ("focal_length_mm", "alpha", "axis_tilt_deg", "centre_x_px", "centre_y_px"):
        e = b[key]
        assert e["ci95"][0] <= e["ci68"][0] <= e["value"] <= e["ci68"][1] <= e["ci95"][1]
    assert b["c_mm"] is None                         # α < 0: the paper's "—"
    assert b["compression_90"]["square"] is None     # the stars reach < 90° off the axis
    assert b["compression_90"]["derivative"]["value"] > 1   # sinh branch grows to the rim
    assert b["points"] == "points.csv" and b["source"] == "points"
    assert post.param_names == PARAM_NAMES and post.samples.shape[1] == len(PARAM_NAMES)
    assert list(post.table.columns) == [
        "name", "x_px", "y_px", "azimuth_deg", "altitude_deg", "theta_deg", "pred_x_px",
        "pred_y_px", "residual_px", "outlier_probability", "outlier"]
    _, _, post_z = fits["zenith"]
    c = post_z.block["c_mm"]
    assert_allclose(c["value"], F_MM / 0.5, rtol=0.01)


def test_intervals_hold_the_truth_fast(fits):
    """A few seeds of the coverage check (the full one is slow-marked below)."""
    misses = 0
    for _, truth, post in fits.values():
        for key, true in (("alpha", truth["alpha"]), ("focal_length_mm", truth["f_mm"])):
            lo, hi = post.block[key]["ci95"]
            misses += not (lo <= true <= hi)
    assert misses <= 1


def test_short_chain_without_frame_size_says_so():
    """No frame size (outliers over the points' box) and a chain cut short: a note each."""
    table, truth = _field(0.5, 8.0, False, 21)
    post = fit_points(table, pixel_pitch_mm=PITCH_MM, seed=21, n_burn=200, max_steps=500)
    assert not post.converged
    assert any("not converged" in n for n in post.notes)
    assert any("no frame size" in n for n in post.notes)
    assert abs(post.block["alpha"]["value"] - truth["alpha"]) < 2 * ALPHA_TOL
    assert sorted(post.block["outliers"]) == truth["wrong"]


def test_equidistant_reference_on_an_equidistant_field():
    table, truth = star_field(n=30, f_mm=F_MM, alpha=0.0, pixel_pitch_mm=PITCH_MM,
                              width_px=FRAME_PX, height_px=FRAME_PX, tilt_deg=0.0,
                              roll_deg=-28.0, noise_px=0.0, n_wrong=0, seed=7)
    ref = fit_equidistant_reference(table, width_px=FRAME_PX, height_px=FRAME_PX)
    assert_allclose(ref.f_px, truth["f_px"], rtol=1e-6)
    assert_allclose([ref.centre_x_px, ref.centre_y_px],
                    [truth["centre_x_px"], truth["centre_y_px"]], atol=1e-4)
    assert_allclose(ref.rotation_deg, 28.0, atol=1e-5)   # the source's sign: −roll
    assert ref.rms_px < 1e-4


# ------------------------------------------------------------------ coverage (slow)
N_COVERAGE_SEEDS = 100


@pytest.fixture(autouse=True)
def _slow_only_when_asked(request):
    """`pytest -q` (the CI command) does not deselect slow tests: skip them unless `-m slow`."""
    if request.node.get_closest_marker("slow") and "slow" not in (
            request.config.getoption("markexpr") or ""):
        pytest.skip("slow statistical run: select it with -m slow")


@pytest.mark.slow
@pytest.mark.timeout(7200)
def test_interval_coverage_over_seeds():
    """95 % intervals of α and f hold the truth in 90–99 % of 100 seeded star fields."""
    rng = np.random.default_rng(2026)
    hits = {"alpha": 0, "focal_length_mm": 0}
    flagged = accurate = 0
    for k in range(N_COVERAGE_SEEDS):
        alpha = float(rng.choice([-0.3, 0.3, 0.5, 0.7]))
        tilt = float(rng.uniform(0, 30))
        mirrored = bool(rng.random() < 0.5)
        table, truth = _field(alpha, tilt, mirrored, 1000 + k)
        post = fit_points(table, pixel_pitch_mm=PITCH_MM, width_px=FRAME_PX,
                          height_px=FRAME_PX, seed=k)
        b = post.block
        for key, true in (("alpha", alpha), ("focal_length_mm", F_MM)):
            lo, hi = b[key]["ci95"]
            hits[key] += lo <= true <= hi
        flagged += sorted(b["outliers"]) == truth["wrong"]
        accurate += (abs(b["alpha"]["value"] - alpha) < ALPHA_TOL
                     and abs(b["focal_length_mm"]["value"] / F_MM - 1) < F_REL_TOL)
    cover = {k: v / N_COVERAGE_SEEDS for k, v in hits.items()}
    print(f"coverage of 95 % intervals over {N_COVERAGE_SEEDS} seeds: {cover}; "
          f"outliers exactly flagged {flagged}; alpha and f within tolerance {accurate}")
    for key, c in cover.items():
        assert 0.90 <= c <= 0.99, (key, c)
    assert flagged >= 0.95 * N_COVERAGE_SEEDS
    assert accurate >= 0.98 * N_COVERAGE_SEEDS
