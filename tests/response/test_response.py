"""Camera response from brackets: accuracy against a known response, the API, bad brackets.

Synthetic brackets come from measure.response.synthetic (known smooth response, smooth random
scene, Poisson + read noise, quantisation, a JPEG round trip for 8-bit, true speeds exact
powers of two while the nominal ones are the dial's rounded 1/15, 1/125 ...).
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from measure import synth
from measure.errors import MeasureError, ResponseError
from measure.response import (
    DEFAULT_METHOD,
    METHODS,
    ResponseCurve,
    check_linearity,
    pair_consistency,
    read_response_csv,
    solve_response,
    standard_series_s,
    write_response_csv,
)
from measure.response.synthetic import TRUE_SPEEDS_S, linearization_error, make_bracket

# named tolerances (small frames here; the benchmark measures full-size ones)
RMS_8BIT = 0.006     # relative rms linearization error, codes 5–95 %, 8-bit JPEG
RMS_16BIT = 0.003    # the same, 16-bit film-scan S-curve
RMS_OTHER_CH = 0.01  # red and blue (chroma-subsampled in the JPEG)
RATIO_ATOL = 0.002   # refined exposure times vs the true powers of two (relative)
PAIR_TOL = 0.02       # worst pair median log-ratio error (the 2 %), small synthetic bracket
FREE_TIME_ATOL = 0.02  # free (flicker) times: the darkest frames, mostly low codes, are off ~1 %


@pytest.fixture(scope="module")
def br8():
    return make_bracket(shape=(240, 360), bits=8, seed=11)


@pytest.fixture(scope="module")
def br16():
    return make_bracket(shape=(240, 360), bits=16, seed=12)


@pytest.fixture(scope="module")
def curve8(br8):
    return solve_response(br8.frames, br8.exposures_nominal_s, bits=8, names=[
        f"b{i:02d}.jpg" for i in range(8)])


@pytest.fixture(scope="module")
def curve16(br16):
    return solve_response(br16.frames, br16.exposures_nominal_s, bits=16)


def _err(curve, br, channel="green"):
    return linearization_error(curve.exposure[channel], br.true_exposure(curve.codes),
                               curve.codes, bits=br.bits)


# --------------------------------------------------------------------------- accuracy


def test_8bit_jpeg_accuracy(curve8, br8):
    rms, worst = _err(curve8, br8)
    assert rms <= RMS_8BIT, (rms, worst)


def test_16bit_scan_accuracy(curve16, br16):
    rms, worst = _err(curve16, br16)
    assert rms <= RMS_16BIT, (rms, worst)
    assert curve16.codes.size == 65536


@pytest.mark.parametrize("channel", ["red", "blue"])
def test_other_channels(curve8, br8, channel):
    assert next(iter(curve8.exposure)) == "green"
    lo, hi = curve8.valid_range[channel]
    # blue never reaches the top codes in this scene: compare where it has data
    zmax = 255
    sel = (curve8.codes >= max(lo, 0.05 * zmax)) & (curve8.codes <= min(hi, 0.95 * zmax))
    e = curve8.exposure[channel][sel]
    t = br8.true_exposure(curve8.codes[sel])
    lr = np.log(e / t)
    rel = np.exp(lr - lr.mean()) - 1
    assert np.sqrt(np.mean(rel ** 2)) <= RMS_OTHER_CH


def test_exposures_refined_to_powers_of_two(curve8, curve16):
    # the times snap to the series only where the data put every frame within 1 % of it
    # (flicker of a few % is measured, not snapped away); the 16-bit S-curve's darkest
    # frame (toe codes only) is ~1.9 % off here, so it stays refined: FREE_TIME_ATOL
    for c in (curve8, curve16):
        assert c.series == "standard"
        snapped = any("snapped" in n for n in c.notes)
        assert_allclose(c.exposures_refined_s, TRUE_SPEEDS_S,
                        rtol=RATIO_ATOL if snapped else FREE_TIME_ATOL)
        assert c.exposures_nominal_s[3] == pytest.approx(1 / 15)
        assert any("standard series" in n for n in c.notes)


def test_nominal_series_when_the_data_prefer_it():
    # a shutter that really runs 1/2, 1/3, 1/5, 1/8, 1/13 s (no third-stop series)
    t = (1 / 2, 1 / 3, 1 / 5, 1 / 8, 1 / 13)
    br = make_bracket(shape=(200, 300), bits=8, seed=4, speeds_true_s=t, speeds_nominal_s=t,
                      jpeg_quality=None, channels=("green",))
    c = solve_response(br.frames, t, bits=8)
    assert c.series == "nominal"
    assert_allclose(c.exposures_refined_s, t, rtol=0.01)


def test_flicker_is_refined_not_snapped():
    br = make_bracket(shape=(200, 300), bits=8, seed=6, flicker=0.05, jpeg_quality=None,
                      channels=("green",))
    # snap_tolerance=0: never snap, so the times are the data's own (the default snaps
    # deviations under 8 %, the bias the free times of the darkest frames can carry)
    c = solve_response(br.frames, br.exposures_nominal_s, bits=8, snap_tolerance=0.0)
    assert any("refined" in n for n in c.notes)
    # the effective times (flicker included) are recovered, up to the gauge (an affine map
    # of ln t fixed on the standard series)
    # frames seen almost only at toe codes (here the two darkest) are not free in the joint
    # fit (their free times would carry the toe's bias, several %): each is timed against
    # its neighbour instead, or, with too few pixels for that, kept on the series, noted
    by_nb = [n for n in c.notes if n.startswith("timed against a neighbour")]
    untimed = [n for n in c.notes if n.startswith("too few usable pixels to time")]
    kept = [i for i in range(8) if untimed and f"frame {i}" in untimed[0]]
    neighboured = [i for i in range(8) if by_nb and f"frame {i} " in by_nb[0]]
    assert len(kept) + len(neighboured) <= 2
    assert_allclose(np.asarray(c.exposures_refined_s)[kept],
                    np.asarray(c.exposures_standard_s)[kept], rtol=1e-9)
    timed = [i for i in range(8) if i not in kept]
    lt = np.log(c.exposures_refined_s)[timed]
    le = np.log(br.exposures_effective_s)[timed]
    A = np.c_[np.ones(len(timed)), le]
    coef, *_ = np.linalg.lstsq(A, lt, rcond=None)
    assert coef[1] == pytest.approx(1.0, abs=0.02)
    assert np.max(np.abs(lt - A @ coef)) < FREE_TIME_ATOL
    assert neighboured  # the darkest frames are timed, not left on the series


def test_fast_shortest_frame_timed_against_its_neighbour():
    # the shortest frame (toe codes only, so not timed by the joint fit) 12 % short: its
    # neighbour comparison finds it, the curve is as good as with the times known
    nominal = tuple(2.0 ** -k for k in range(1, 9))
    true = (*nominal[:-1], 0.88 * nominal[-1])
    br = make_bracket(shape=(400, 600), bits=16, seed=4, speeds_true_s=true,
                      speeds_nominal_s=nominal, jpeg_quality=None, channels=("green",))
    c = solve_response(br.frames, nominal, bits=16)
    timed = [n for n in c.notes if n.startswith("timed against a neighbour")]
    assert timed and "frame 7 " in timed[0]
    ratio = np.asarray(c.exposures_refined_s) / np.asarray(br.exposures_effective_s)
    assert abs(ratio[-1] / ratio[-2] - 1) < 0.03  # −12 % found to within 3 %
    rms, _ = linearization_error(c.exposure["green"], br.true_exposure(c.codes), c.codes,
                                 bits=16)
    assert rms < 0.005  # measured 0.36 %
    # every time left on the series instead (plausible_deviation=0): the curve is further off
    kept = solve_response(br.frames, nominal, bits=16, plausible_deviation=0.0)
    rms_kept, _ = linearization_error(kept.exposure["green"], br.true_exposure(kept.codes),
                                      kept.codes, bits=16)
    assert rms_kept > 1.5 * rms


def test_monotonic_and_masked(curve8, curve16):
    for c in (curve8, curve16):
        for ch, e in c.exposure.items():
            lo, hi = c.valid_range[ch]
            v = e[lo:hi + 1]
            assert np.all(np.isfinite(v)) and np.all(v > 0)
            assert np.all(np.diff(v) >= 0)
            assert np.isnan(e[0]) and np.isnan(e[-1])  # black and saturated codes
            assert np.all(np.isnan(e[:lo])) and np.all(np.isnan(e[hi + 1:]))


def test_linearize(curve8):
    lo, hi = curve8.valid_range["green"]
    codes = np.array([[0, lo, 128], [hi, 255, 200]], dtype=np.uint8)
    out = curve8.linearize(codes)
    assert out.dtype == np.float32 and out.shape == codes.shape
    assert np.isnan(out[0, 0]) and np.isnan(out[1, 1])
    assert out[0, 2] == pytest.approx(curve8.exposure["green"][128], rel=1e-6)
    mid = curve8.linearize(np.array([128.5]))[0]
    e = curve8.exposure["green"]
    assert e[128] <= mid <= e[129]
    with pytest.raises(ResponseError, match="no channel"):
        curve8.linearize(codes, channel="infrared")


def test_residual_profile_for_the_report(curve8):
    p = curve8.residuals["green"]
    assert p.code.shape == p.rms.shape == p.median.shape == p.count.shape
    assert 0 < curve8.residual_rms < 0.2
    sel = (p.count > 100) & (p.code > 0.05 * 255)  # the darkest codes are noise-dominated
    assert np.nanmax(np.abs(p.median[sel])) < 0.05
    block = curve8.to_block()
    assert block["series"] == "standard" and len(block["exposures_refined_s"]) == 8


def test_inputs_not_modified(br8):
    before = [f.copy() for f in br8.frames["green"]]
    solve_response({"green": br8.frames["green"]}, br8.exposures_nominal_s, bits=8)
    for a, b in zip(before, br8.frames["green"], strict=True):
        assert np.array_equal(a, b)


def test_robertson_registered_and_sane(br8):
    assert DEFAULT_METHOD in METHODS and "robertson2003" in METHODS
    c = solve_response({"green": br8.frames["green"]}, br8.exposures_nominal_s, bits=8,
                       method="robertson2003")
    rms, _ = _err(c, br8)
    assert rms < 0.05
    lo, hi = c.valid_range["green"]
    assert np.all(np.diff(c.exposure["green"][lo:hi + 1]) >= 0)


def test_pair_consistency_of_synthetic(curve8, br8):
    pairs = pair_consistency(br8.frames["green"], curve8.exposures_refined_s,
                             curve8.linearize, bits=8)
    assert len(pairs) >= 5
    assert max(abs(e) for *_, e, _ in pairs) < PAIR_TOL


def test_pair_consistency_floor_with_the_exact_curve():
    """The check itself is biased when the compared codes choose the pixels; a third frame
    choosing them removes most of it (measured on 300×450 16-bit: 2.3–2.6 % vs 0.1–0.2 %)."""
    br = make_bracket(shape=(300, 450), bits=16, seed=0)
    te = br.true_exposure(np.arange(2 ** 16)).astype(np.float64)
    t_true = 2.0 ** np.round(np.log2(br.exposures_nominal_s))

    def lin(z):
        return np.interp(z, np.arange(te.size), te)

    pair = pair_consistency(br.frames["green"], t_true, lin, bits=16)
    indep = pair_consistency(br.frames["green"], t_true, lin, bits=16, selection="independent")
    assert len(pair) == len(indep) == 7
    worst_pair = max(abs(e) for *_, e, _ in pair)
    worst_indep = max(abs(e) for *_, e, _ in indep)
    assert worst_pair > 0.01  # the floor is real, and documented
    assert worst_indep < 0.006 < worst_pair
    with pytest.raises(ValueError, match="selection"):
        pair_consistency(br.frames["green"], t_true, lin, bits=16, selection="both")


def test_standard_series():
    assert_allclose(standard_series_s([1 / 15, 1 / 30, 1 / 125, 15, 2.5, 1 / 3]),
                    [1 / 16, 1 / 32, 1 / 128, 16, 2 ** (4 / 3), 2 ** (-5 / 3)])


# --------------------------------------------------------------------------- response.csv


def test_csv_round_trip(curve8, tmp_path):
    p = write_response_csv(tmp_path / "response.csv", curve8)
    head = p.read_text().splitlines()[0]
    assert head == "code,green,red,blue"
    back = read_response_csv(p)
    assert isinstance(back, ResponseCurve) and back.bits == 8
    for ch in ("green", "red", "blue"):
        a, b = curve8.exposure[ch], back.exposure[ch]
        assert np.array_equal(np.isnan(a), np.isnan(b))
        assert_allclose(a[np.isfinite(a)], b[np.isfinite(b)], rtol=1e-8)
        assert back.valid_range[ch] == curve8.valid_range[ch]


def test_csv_16bit_round_trip(curve16, tmp_path):
    back = read_response_csv(write_response_csv(tmp_path / "r.csv", curve16))
    assert back.bits == 16 and back.codes.size == 65536


@pytest.mark.parametrize(("text", "match"), [
    ("code,red\n0,1\n1,2\n", "code,green"),
    ("code,green\n0,1\n2,2\n", "0…N−1"),
    ("code,green\n0,2\n1,1\n", "non-decreasing"),
    ("code,green\n0,1\n1,x\n", "numbers"),
    ("code,green\n0,1\n1,2\n2,3\n", "power of two"),
])
def test_csv_bad(tmp_path, text, match):
    p = tmp_path / "response.csv"
    p.write_text(text)
    with pytest.raises(ResponseError, match=match):
        read_response_csv(p)


def test_csv_missing(tmp_path):
    with pytest.raises(ResponseError, match="cannot read"):
        read_response_csv(tmp_path / "nope.csv")


# --------------------------------------------------------------------------- bad brackets


@pytest.fixture(scope="module")
def small():
    br = make_bracket(shape=(160, 240), bits=8, seed=2, channels=("green",), jpeg_quality=None)
    return br.frames["green"], list(br.exposures_nominal_s)


def test_unknown_method(small):
    g, t = small
    with pytest.raises(ResponseError, match="not one of: debevec1997, robertson2003"):
        solve_response({"green": g}, t, bits=8, method="gauss1809")


def test_two_frames_noted(small):
    g, t = small
    c = solve_response({"green": g[2:4]}, t[2:4], bits=8)
    assert any("cannot be refined" in n for n in c.notes)
    assert_allclose(c.exposures_refined_s, [1 / 8, 1 / 16])


def test_one_frame(small):
    g, t = small
    with pytest.raises(ResponseError, match="at least two"):
        solve_response({"green": g[:1]}, t[:1], bits=8)


def test_all_at_one_exposure(small):
    g, _ = small
    with pytest.raises(ResponseError, match="one exposure"):
        solve_response({"green": g}, [1 / 8] * len(g), bits=8)


def test_frame_out_of_order(small):
    g, t = small
    bad = [t[0], t[1], t[3], t[2], *t[4:]]
    with pytest.raises(ResponseError, match="out of order"):
        solve_response({"green": g}, bad, bits=8, names=[f"b{i}.jpg" for i in range(8)])


def test_frame_mislabelled(small):
    g, t = small
    bad = list(t)
    bad[3] = t[3] / 2  # in order, but a stop off
    with pytest.raises(ResponseError, match="data put it at"):
        solve_response({"green": g}, bad, bits=8)


def test_shuffled_frames_are_sorted(small):
    g, t = small
    perm = [3, 1, 0, 2, 7, 5, 6, 4]
    c = solve_response({"green": [g[i] for i in perm]}, [t[i] for i in perm], bits=8)
    # not snapped (the darkest frame's free time is 1.3 % off, beyond the 1 % snap tolerance)
    assert_allclose(c.exposures_refined_s, [TRUE_SPEEDS_S[i] for i in perm],
                    rtol=FREE_TIME_ATOL)
    assert any("not in order" in n for n in c.notes)


@pytest.mark.parametrize(("which", "value", "word"), [(0, 255, "saturated"), (7, 0, "black")])
def test_saturated_or_black_frame_not_used(small, which, value, word):
    g, t = small
    g2 = list(g)
    g2[which] = np.full_like(g[0], value)
    c = solve_response({"green": g2}, t, bits=8)
    assert not c.frames_used[which] and sum(c.frames_used) == 7
    assert any(word in n and "not used" in n for n in c.notes)
    assert np.all(np.isfinite(c.exposures_refined_s))


def test_codes_never_vary(small):
    g, t = small
    with pytest.raises(ResponseError, match="never vary"):
        solve_response({"green": [np.full_like(x, 100) for x in g]}, t, bits=8)


def test_identical_frames(small):
    g, t = small
    with pytest.raises(ResponseError, match="do not change"):
        solve_response({"green": [g[3]] * 8}, t, bits=8)


@pytest.mark.parametrize(("kw", "match"), [
    ({"exposures_s": [1, 2, -1, 4, 5, 6, 7, 8]}, "must be > 0"),
    ({"exposures_s": [1, 2]}, "2 exposure times for 8 frames"),
    ({"bits": 7}, "outside 0…127"),
    ({"bits": 0}, "bits must be"),
])
def test_bad_arguments(small, kw, match):
    g, t = small
    args = {"exposures_s": t, "bits": 8} | kw
    with pytest.raises(MeasureError, match=match):
        solve_response({"green": g}, args["exposures_s"], bits=args["bits"])


def test_float_codes_rejected(small):
    g, t = small
    with pytest.raises(ResponseError, match="not integer codes"):
        solve_response({"green": [x / 255.0 for x in g]}, t, bits=8)


def test_shape_mismatch(small):
    g, t = small
    with pytest.raises(ResponseError, match="first frame"):
        solve_response({"green": [*g[:-1], g[-1][:-1]]}, t, bits=8)


# --------------------------------------------------------------------------- raw linearity


def _raw_bracket(power=1.0, seed=3):
    rng = np.random.default_rng(seed)
    base = np.exp(rng.uniform(-5, 0, (200, 300)))
    t = [1 / 2, 1 / 4, 1 / 8, 1 / 15, 1 / 30]
    frames, valid = [], []
    for tt in standard_series_s(t):
        x = np.clip(base * tt * 2, 0, 1) ** power
        x = x + rng.normal(0, 0.001, x.shape)
        frames.append(x.astype(np.float32))
        valid.append(x < 0.99)
    return frames, t, valid


def test_linearity_of_a_linear_raw_bracket():
    frames, t, valid = _raw_bracket()
    chk = check_linearity(frames, t, valid)
    assert chk.max_deviation < 0.01
    assert_allclose(chk.ratio_measured, chk.ratio_expected, rtol=0.01)


def test_linearity_catches_a_nonlinear_bracket():
    frames, t, valid = _raw_bracket(power=1.15)
    assert check_linearity(frames, t, valid).max_deviation > 0.05


def test_linearity_bad_input():
    frames, t, _ = _raw_bracket()
    with pytest.raises(ResponseError, match="two exposures"):
        check_linearity(frames[:1], t[:1])
    with pytest.raises(ResponseError, match="must be > 0"):
        check_linearity(frames, [0, *t[1:]])


# --------------------------------------------------------------------------- renderer brackets

RENDER_TIME_RTOL = 0.015  # refined vs true effective times (flicker ±3 % included)
RENDER_RMS_8BIT = 0.005   # linearization rms, codes 5–95 %, vs the renderer's true curve


@pytest.fixture(scope="session")
def rendered_bracket(tmp_path_factory):
    """An 8-frame JPEG bracket of measure.synth's bracket scene (fisheye circle, black
    surround, lamp flicker ±3 %), 400×300 px, and its truth."""
    import json

    from measure.ingest.decode import read_image

    out = tmp_path_factory.mktemp("rendered-bracket")
    cam = synth.Camera(width_px=400, height_px=300, pixel_pitch_mm=0.059, capture="jpeg",
                       full_well_e=160000.0, sensitivity_e=160000.0 * 0.8 * 60.0,
                       read_noise_e=24.0, centre_offset_px=(3.2, -2.1), roll_deg=0.8)
    synth.make_session(out, lens=synth.paper_lens("nikon-8mm", 5.6), camera=cam,
                       scene=synth.Scene(), mapping_pans_deg=(), illumination_pans_deg=(),
                       seed=1)
    truth = json.loads((out / "truth.json").read_text())
    shots = [x for x in truth["images"] if x["kind"] == "bracket"]
    frames = [np.asarray(read_image(out / x["file"]).planes["green"].data) for x in shots]
    nominal = [x["exposure_nominal_s"] for x in shots]
    effective = np.array([x["exposure_s"] * x["flicker_gain"] for x in shots])
    return frames, nominal, effective, truth["response"]


def test_rendered_bracket_times_and_curve(rendered_bracket):
    frames, nominal, effective, resp = rendered_bracket
    c = solve_response({"green": frames}, nominal, bits=8)
    # the black surround of the image circle is recognised and left out
    assert any("do not respond" in n for n in c.notes)
    assert_allclose(c.exposures_refined_s, effective, rtol=RENDER_TIME_RTOL)
    codes = np.asarray(resp["codes"])
    sel = (codes >= 0.05 * 255) & (codes <= 0.95 * 255)
    e = c.exposure["green"][codes[sel]]
    lr = np.log(e / np.asarray(resp["relative_exposure"])[sel])
    rel = np.exp(lr - lr.mean()) - 1
    assert np.sqrt(np.mean(rel ** 2)) <= RENDER_RMS_8BIT


# --------------------------------------------------------------------------- registration

def test_frames_of_a_still_camera_are_not_moved(curve8, curve16):
    for c in (curve8, curve16):
        assert all(s == (0, 0) for s in c.frame_shifts_px)
        assert not any("moved between exposures" in n for n in c.notes)
        assert "frame_shifts_px" not in c.to_block()


def test_a_camera_that_moved_is_registered():
    # one bracket rendered larger, each frame cut at its own offset: the camera crept by
    # up to 9 px over the exposures
    br = make_bracket(shape=(420, 620), bits=8, seed=2, jpeg_quality=None,
                      channels=("green", "red"), detail=0.5)
    offs = [(0, 0), (1, 0), (3, 1), (4, 2), (6, 2), (7, 3), (9, 3), (9, 4)]
    H, W = 400, 600

    def cut(fr, o):
        return np.ascontiguousarray(fr[10 + o[1]:10 + o[1] + H, 5 + o[0]:5 + o[0] + W])

    moved = {c: [cut(f, o) for f, o in zip(br.frames[c], offs, strict=True)] for c in br.frames}
    still = {c: [cut(f, (0, 0)) for f in br.frames[c]] for c in br.frames}
    c = solve_response(moved, br.exposures_nominal_s, bits=8)
    ref = solve_response(still, br.exposures_nominal_s, bits=8)
    order = np.argsort(br.exposures_nominal_s)
    got = np.asarray(c.frame_shifts_px) - np.asarray(c.frame_shifts_px)[order[0]]
    # frame j cut at offset o_j shows at pixel x − o_j what the first frame shows at x
    want = -(np.asarray(offs) - np.asarray(offs)[order[0]])
    assert_allclose(got, want, atol=0)
    assert any("moved between exposures" in n for n in c.notes)
    assert c.to_block()["frame_shifts_px"] == [list(s) for s in c.frame_shifts_px]
    truth = br.true_exposure(c.codes)
    rms, _ = linearization_error(c.exposure["green"], truth, c.codes, bits=8)
    rms_ref, _ = linearization_error(ref.exposure["green"], truth, ref.codes, bits=8)
    assert rms < max(1.5 * rms_ref, 0.006), (rms, rms_ref)
    # not registered, the same frames give a worse curve
    bad = solve_response(moved, br.exposures_nominal_s, bits=8, align=False)
    rms_bad, _ = linearization_error(bad.exposure["green"], truth, bad.codes, bits=8)
    assert rms_bad > rms


def test_linearize_8_bit_codes_is_the_table_look_up(curve8):
    """The uint8 path (one OpenCV look-up) gives the table's values, NaN where unusable,
    for any shape and memory layout; integer codes of other types give the same."""
    e = curve8.exposure["red"].astype(np.float32)
    rng = np.random.default_rng(3)
    z = rng.integers(0, 256, size=(40, 60), dtype=np.uint8)
    for codes in (z, z[:, ::3], z.T, z[None], z[0], z[:0]):
        out = curve8.linearize(codes, "red")
        assert out.shape == codes.shape and out.dtype == np.float32
        assert np.array_equal(out, e[codes], equal_nan=True)
    assert np.isnan(curve8.linearize(np.array([0], np.uint8), "red")).any() == np.isnan(e[0])
    assert np.array_equal(curve8.linearize(z.astype(np.int64), "red"), e[z], equal_nan=True)
