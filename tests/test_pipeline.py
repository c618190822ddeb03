"""The orchestrator end to end on small rendered sessions: contract, cache, skips, errors."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from measure import pipeline
from measure.errors import MeasureError
from measure.synth import Camera, Lens, Scene, make_session

SMALL = dict(width_px=640, height_px=420, pixel_pitch_mm=0.0118 * 3.1, supersample=3)

# The published targets (README) and ceilings on the 95 % half-width, in the quantity's
# units: α, f in %, RI in points. This run measures about 5e-5, 0.002 % and 0.4 points.
TARGET = {"alpha": 0.002, "f_pct": 0.1, "ri_pts": 0.5}
CEILING = {"alpha": 0.004, "f_pct": 0.2, "ri_pts": 1.0}
# this lens's knee: F falls from 0.95 to 0.74 between 88° and 90°, where the fitted curve's
# 95 % half-width is measured 1.6 points (88°) and 1.2 points (90°): the wider ceiling
# there is the knee's, not a loosening of the check (80°: 0.33 points, under 1.0)
KNEE_CEILING_PTS = {"88": 2.5, "90": 2.5}


def assert_estimate(e: dict, truth: float, *, scale: float, kind: str, label: str,
                    ceiling: float | None = None) -> None:
    """The value within the target of the truth, the 95 % interval holding the truth, and
    the interval no wider than its ceiling (so neither a wrong value nor an inflated
    interval passes)."""
    lo, hi = e["ci95"]
    err, half = (e["value"] - truth) * scale, (hi - lo) / 2 * abs(scale)
    assert abs(err) <= TARGET[kind], f"{label}: error {err:+.4g} beyond {TARGET[kind]}"
    assert lo <= truth <= hi, f"{label}: 95 % interval [{lo:.6g}, {hi:.6g}] misses {truth:.6g}"
    ceiling = CEILING[kind] if ceiling is None else ceiling
    assert half <= ceiling, f"{label}: 95 % half-width {half:.4g} above {ceiling}"


def _tree_hashes(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def session_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pipeline") / "small-f5.6"
    make_session(root, lens=Lens(field_stop_deg=94.0), camera=Camera(capture="jpeg", **SMALL),
                 scene=Scene(),
                 mapping_pans_deg=(0.0,), illumination_pans_deg=(-40, -20, 0, 20, 40), seed=3)
    # the rig as rendered: tape and table exact (the targets guard the measurement itself)
    toml = root / "session.toml"
    exact = "tape_scale_tolerance = 0.0\ntable_diameter_tolerance_mm = 0.0\n"
    toml.write_text(toml.read_text().replace("\n[setup]\n", "\n[setup]\n" + exact, 1))
    return root


@pytest.fixture(scope="session")
def first_run(session_dir, tmp_path_factory):
    before = _tree_hashes(session_dir)
    out = tmp_path_factory.mktemp("out") / "r"
    res = pipeline.run(session_dir, out=out)
    return res, before


def test_run_follows_the_contract(first_run, session_dir):
    res, _ = first_run
    assert res.exit_code == 0, res.error_line
    doc = json.loads((res.out_dir / "results.json").read_text())
    assert doc["schema"] == "measure.results/1"
    assert set(doc["stages"]) == {"ingest", "response", "mapping", "illumination", "report"}
    assert all(v in ("ran", "cached") or v.startswith("skipped") for v in doc["stages"].values())
    for key in ("name", "lens", "camera", "f_number", "pixel_pitch_mm"):
        assert key in doc["session"]
    m = doc["mapping"]
    for key in ("focal_length_mm", "alpha", "c_mm", "compression_90", "edges_used",
                "edge_residual_rms_px", "edges"):
        assert key in m, key
    for e in (m["focal_length_mm"], m["alpha"], m["compression_90"]["derivative"]):
        assert set(e) == {"value", "ci68", "ci95"}
        assert e["ci95"][0] <= e["ci68"][0] <= e["value"] <= e["ci68"][1] <= e["ci95"][1]
    il = doc["illumination"]
    assert set(il["relative"]) == {"80", "88", "90", "100"}
    assert il["relative"]["100"] is None          # the field stops at 94°
    assert il["curve"] == "illumination.csv" and il["reach_deg"] < 95
    assert doc["response"]["curve"] == "response.csv"
    for name in ("report.html", "edges.csv", "illumination.csv", "response.csv"):
        assert (res.out_dir / name).is_file(), name
    truth = json.loads((session_dir / "truth.json").read_text())
    tm, ti = truth["mapping"], truth["illumination"]["relative"]
    assert_estimate(m["alpha"], tm["alpha"], scale=1.0, kind="alpha", label="alpha")
    assert_estimate(m["focal_length_mm"], tm["focal_length_mm"],
                    scale=100 / tm["focal_length_mm"], kind="f_pct", label="f (%)")
    for a in ("80", "88", "90"):
        assert_estimate(il["relative"][a], ti[a], scale=100.0, kind="ri_pts", label=f"RI{a}",
                        ceiling=KNEE_CEILING_PTS.get(a))
    # lateral colour (red − blue image radius) against the renderer's truth: each 95 %
    # interval holds it (measured 0.0182 [0.0174, 0.0190] mm at 80° against 0.0181)
    for a, t in tm["lateral_color_mm"].items():
        e = m["lateral_color_mm"][a]
        assert (e is None) == (t is None), a
        if t is not None:
            assert e["ci95"][0] <= t <= e["ci95"][1], (a, e, t)
            assert abs(e["value"] - t) < 1e-3, (a, e["value"], t)


def test_inputs_are_never_modified(first_run, session_dir):
    _, before = first_run
    assert _tree_hashes(session_dir) == before


def test_api_returns_tables(first_run):
    res, _ = first_run
    assert {"k", "theta_deg", "r_px", "sigma_px", "residual_px", "used"} <= set(res.edges.columns)
    assert {"theta_deg", "value"} <= set(res.illumination_curve.columns)


def test_rerun_is_cached_and_one_changed_image_reruns_only_illumination(first_run, session_dir,
                                                                        tmp_path):
    res, _ = first_run
    again = pipeline.run(session_dir, out=res.out_dir)
    assert again.stages["response"] == "cached"
    assert again.stages["mapping"] == "cached"
    assert again.stages["illumination"] == "cached"
    assert again.timings_s["total"] < res.timings_s["total"]

    copy = tmp_path / "changed"
    shutil.copytree(session_dir, copy)
    out = tmp_path / "out"
    shutil.copytree(res.out_dir, out)
    wall = sorted((copy / "illumination").iterdir())[1]
    other = sorted((copy / "illumination").iterdir())[2]
    wall.write_bytes(other.read_bytes())  # one illumination image changed
    changed = pipeline.run(copy, out=out)
    assert changed.stages["mapping"] == "cached"
    assert changed.stages["response"] == "cached"
    assert changed.stages["illumination"] == "ran"


def test_corrupt_cache_is_recomputed_with_a_note(first_run, session_dir, tmp_path):
    res, _ = first_run
    out = tmp_path / "out"
    shutil.copytree(res.out_dir, out)
    for p in (out / ".cache").glob("mapping-*.pkl"):
        p.write_bytes(b"not a pickle")
    again = pipeline.run(session_dir, out=out)
    assert again.stages["mapping"] == "ran"
    assert any("unreadable" in n for n in again.results.get("notes", []))


def test_mapping_only_session_skips_with_reasons(tmp_path):
    root = tmp_path / "map-only"
    # raw: the green plane is half resolution, so the squares need a larger frame
    make_session(root, lens=Lens(), scene=Scene(), bracket=False, mapping_pans_deg=(0.0,),
                 camera=Camera(capture="dng", width_px=1400, height_px=920,
                               pixel_pitch_mm=0.0118 * 2000 / 1400, supersample=3),
                 illumination_pans_deg=(), seed=1)
    res = pipeline.run(root, out=tmp_path / "out")
    assert res.exit_code == 0, res.error_line
    assert res.stages["response"] == "skipped: raw files are linear"
    assert res.stages["illumination"] == "skipped: no illumination images"
    assert "illumination" not in res.results


def test_small_raw_frame_maps_on_the_green_of_every_site(tmp_path):
    """At 1000 px the tape is ~4 px high: 2 rows of 2×2 green blocks were too few (it failed
    with TapeNotFound); the full-resolution green measures it."""
    import json as _json

    root = tmp_path / "small-raw"
    make_session(root, lens=Lens(), scene=Scene(), bracket=False, mapping_pans_deg=(0.0,),
                 camera=Camera(capture="dng", width_px=1000, height_px=656,
                               pixel_pitch_mm=0.0236, supersample=3),
                 illumination_pans_deg=(), seed=2)
    res = pipeline.run(root, out=tmp_path / "out")
    assert res.exit_code == 0, res.error_line
    m = res.results["mapping"]
    truth = _json.loads((root / "truth.json").read_text())["mapping"]
    assert abs(m["alpha"]["value"] - truth["alpha"]) < 0.002
    assert abs(m["focal_length_mm"]["value"] / truth["focal_length_mm"] - 1) < 0.001
    assert any("green of every site" in n for n in m.get("notes", []))


def test_illumination_without_geometry_fails_with_one_line(tmp_path):
    root = tmp_path / "wall-only"
    make_session(root, lens=Lens(), camera=Camera(capture="dng", **SMALL), scene=Scene(),
                 bracket=False, mapping_pans_deg=(), illumination_pans_deg=(-20, 0, 20), seed=1)
    res = pipeline.run(root, out=tmp_path / "out")
    assert res.exit_code == 1
    assert res.stages["illumination"].startswith("failed: session.toml: illumination needs")
    assert (tmp_path / "out" / "results.json").is_file()   # what succeeded is still written


def test_cli_bad_manifest_is_one_line_exit_2(tmp_path):
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "session.toml").write_text("schema = 1\n[camera]\npixel_pitch_mm = -1\n")
    proc = subprocess.run([sys.executable, "-m", "measure.cli", "run", str(tmp_path / "bad"),
                           "--out", str(tmp_path / "o"), "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "pixel_pitch_mm" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_output_inside_session_is_refused(session_dir):
    with pytest.raises(MeasureError, match="must not be inside the session"):
        pipeline.run(session_dir, out=session_dir / "out")


def _run_in_daemon(args):
    session_dir, out = args
    res = pipeline.run(session_dir, out=out, use_cache=False)
    return res.exit_code, res.stages.get("report")


def test_run_inside_a_daemonic_pool_worker_draws_figures_in_turn(session_dir, tmp_path):
    """A multiprocessing.Pool worker may not fork: the report is drawn in the process."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(1) as pool:
        code, report = pool.apply(_run_in_daemon, ((session_dir, tmp_path / "out"),))
    assert code == 0 and report == "ran"
    assert (tmp_path / "out" / "report.html").read_text().count("<figure") >= 5


# --------------------------------------------------------------------------- start-up


def test_warmup_imports_every_group_the_session_uses():
    from measure.session import load_session

    s = load_session(Path(__file__).resolve().parents[1] / "sample_data" / "nikon-8mm-f5.6")
    warm = pipeline._Warmup.for_session(s)
    for group in warm.groups:
        warm.wait(group)
    assert set(warm.groups) == set(pipeline._STAGE_MODULES)
    assert set(warm.cpu_s) == set(warm.groups)
    for names in pipeline._STAGE_MODULES.values():
        assert all(n in sys.modules for n in names)
    warm.wait("not a group")  # returns at once


def test_early_decode_serves_the_stages_the_same_images(tmp_path):
    from measure.cache import StageCache
    from measure.session import load_session
    from measure.store import ImageStore

    s = load_session(Path(__file__).resolve().parents[1] / "sample_data" / "nikon-8mm-f5.6")
    ctx = pipeline._Context(s, StageCache(tmp_path / ".cache", enabled=False), ImageStore(),
                            {"knobs": {}})
    pipeline._start_early_decode(ctx)
    assert set(ctx.early) == {"bracket", "mapping"}
    channels = pipeline._mapping_channels(s)
    got = pipeline._images(ctx, s.mapping, channels, "mapping")   # waits for its decode
    assert "mapping" not in ctx.early
    want = ImageStore().load(s.mapping, channels, label="mapping")
    for a, b in zip(got, want, strict=True):
        assert a.sha256 == b.sha256 and set(a.planes) == set(b.planes)
        assert all((a.planes[c].data == b.planes[c].data).all() for c in channels)
    # asked again (or for fewer planes), the store serves what it holds: nothing decoded twice
    assert pipeline._images(ctx, s.mapping, ("green",), "mapping")[0] is got[0]
    pipeline._await_early(ctx)


def test_wall_pictures_read_ahead_give_the_same_illumination(session_dir, tmp_path,
                                                             monkeypatch):
    """The wall pictures decoded ahead (while the posterior samples) are the pictures the
    stage would decode itself: illumination.csv is byte-identical without the read-ahead."""
    from measure.store import ReadAhead

    served = []
    take = ReadAhead.take

    def spy(self, k):
        img = take(self, k)
        served.append(img is not None)
        return img

    monkeypatch.setattr(ReadAhead, "take", spy)
    ahead = pipeline.run(session_dir, out=tmp_path / "ahead", use_cache=False)
    assert ahead.exit_code == 0 and any(served)
    monkeypatch.setattr(pipeline, "WALL_READ_AHEAD_BYTES", 0)   # the thread waits at once
    served.clear()
    own = pipeline.run(session_dir, out=tmp_path / "own", use_cache=False)
    assert own.exit_code == 0 and served and not any(served)
    assert ((tmp_path / "ahead" / "illumination.csv").read_bytes()
            == (tmp_path / "own" / "illumination.csv").read_bytes())


def test_raw_wall_pictures_are_not_read_ahead(tmp_path):
    """LibRaw's decode holds the GIL much of the time (it would slow the sampler it runs
    beside): raw walls are decoded by the illumination stage itself."""
    import dataclasses

    from measure.cache import StageCache
    from measure.session import load_session
    from measure.store import ImageStore

    s = load_session(Path(__file__).resolve().parents[1] / "sample_data" / "nikon-8mm-f5.6")
    ctx = pipeline._Context(s, StageCache(tmp_path / ".cache", enabled=False), ImageStore(),
                            {"knobs": {}})
    pipeline._read_walls_ahead(ctx)                       # JPEG walls: read ahead
    assert ctx.walls_ahead is not None
    ctx.walls_ahead.close()
    raw = [dataclasses.replace(sh, path=sh.path.with_suffix(".dng")) for sh in s.illumination]
    ctx = pipeline._Context(dataclasses.replace(s, illumination=raw),
                            StageCache(tmp_path / ".cache", enabled=False), ImageStore(),
                            {"knobs": {}})
    pipeline._read_walls_ahead(ctx)
    assert ctx.walls_ahead is None
