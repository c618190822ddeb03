"""A small synthetic but self-consistent report for tests and docs (nothing measured)."""

from __future__ import annotations

import numpy as np

from measure.report.inputs import (
    FileRecord,
    IlluminationInputs,
    MappingInputs,
    ReportImage,
    ReportInputs,
    ResponseInputs,
    SessionInfo,
    collect_versions,
)


def example_report(seed: int = 0, *, f_mm: float = 7.958, alpha: float = 0.46,
                   pixel_pitch_mm: float = 0.0118, reach_deg: float = 92.3,
                   lens: str = "Nikon 8mm f/2.8", f_number: float = 5.6,
                   n_params: int = 5) -> tuple[dict, ReportInputs]:
    """A small synthetic but self-consistent (results, inputs) pair for tests and docs.

    Edges lie on the model r(θ; f, α) (``measure.model.radius``) with 0.05 px noise; the
    posterior is a correlated normal around (f, α); the illumination curve passes through
    the paper's Nikon 8 mm @ f/5.6 values (97, 95, 74 % at 80, 88, 90°). Nothing here is a
    measurement: it only exercises every section of the report. ``n_params`` (2 to 5)
    trims the posterior to its first columns (f, α, centre x, centre y, roll): fewer
    panels draw faster.

    >>> results, inputs = example_report(reach_deg=89.4)
    >>> results["illumination"]["relative"]["90"] is None
    True
    """
    rng = np.random.default_rng(seed)
    cx, cy = _WIDTH / 2 + 3.2, _HEIGHT / 2 - 2.1
    n_params = int(min(max(n_params, 2), 5))
    chain, samples, names = _example_chain(rng, f_mm, alpha, cx, cy, n_params)
    edges = _example_edges(rng, f_mm / pixel_pitch_mm, alpha, pixel_pitch_mm, reach_deg, cx, cy)
    thumb = _example_thumbnail(f_mm / pixel_pitch_mm, alpha, reach_deg, cx, cy)
    mapping = _example_mapping_block(samples, edges, alpha, reach_deg)
    lat_t = np.arange(10, min(reach_deg, 90) + 1e-9, 10.0)
    lateral = {"red − green": (lat_t, 2.0 * (lat_t / 90) ** 3, np.full(lat_t.size, 0.25)),
               "blue − green": (lat_t, -3.0 * (lat_t / 90) ** 3, np.full(lat_t.size, 0.25))}
    table, relative = _example_illumination(reach_deg)
    wy, wx = np.mgrid[-30:30.1:1.0, -150:150.1:2.0]
    wall = 1 + 0.18 * np.cos(np.radians(wx) * 1.3) + 0.06 * wy / 30 + rng.normal(0, 0.005,
                                                                                 wx.shape)
    gains = {f"illumination/w{i:02d}.jpg": float(1 + 0.02 * np.sin(i)) for i in range(9)}
    results = {
        "schema": "measure.results/1",
        "session": {"name": "nikon-8mm-f5.6", "lens": lens, "camera": "Nikon D1",
                    "f_number": f_number, "pixel_pitch_mm": pixel_pitch_mm},
        "stages": {"ingest": "ran", "response": "ran", "mapping": "ran",
                   "illumination": "ran", "points": "skipped: no points images",
                   "report": "ran"},
        "response": {"linear": False, "method": "debevec1997", "curve": "response.csv"},
        "mapping": mapping,
        "illumination": {"relative": relative, "reach_deg": float(reach_deg),
                         "curve": "illumination.csv",
                         "left_right_difference": {"value": 0.004, "ci68": [0.001, 0.007],
                                                   "ci95": [-0.002, 0.010]}},
    }
    response, files = _example_response_and_files(rng, gains)
    inputs = ReportInputs(
        session=SessionInfo(name="nikon-8mm-f5.6", lens=lens, camera="Nikon D1",
                            camera_kind="digital", f_number=f_number,
                            pixel_pitch_mm=pixel_pitch_mm, protocol_name="kumler-bauer-2000",
                            protocol_source="bundled: protocols/kumler-bauer-2000.toml",
                            folder="sample_data/nikon-8mm-f5.6", files=tuple(files)),
        versions=collect_versions(), date="2026-12-14 03:30 UTC", response=response,
        mapping=MappingInputs(edges=edges, samples=samples, param_names=tuple(names),
                              chain=chain,
                              tau=np.array([25.0, 24.0, 26.0, 25.5, 23.9])[:n_params],
                              n_steps=chain.shape[0], burn_in=_BURN, converged=True,
                              pixel_pitch_mm=pixel_pitch_mm, image=thumb,
                              image_name="mapping/m00.jpg", centre_xy_px=(cx, cy),
                              lateral_color=lateral,
                              truths={"f_mm": f_mm, "alpha": alpha}),
        illumination=IlluminationInputs(table=table, wall=wall,
                                        wall_extent_deg=(-150, 150, -30, 30), gains=gains,
                                        angles_deg=(80.0, 88.0, 90.0, 100.0)),
        warnings=("bracket/b00.jpg: 3.2 % of the wall pixels are saturated (masked)",))
    return results, inputs


_WIDTH, _HEIGHT = 2000, 1312
_BURN = 300


def _example_chain(rng, f_mm, alpha, cx, cy, n_params):
    """f, α correlated (ρ = 0.8), plus the centre and roll; an AR(1) chain with τ ≈ 25."""
    names = ["f_mm", "alpha", "cx_px", "cy_px", "roll_deg"]
    mean = np.array([f_mm, alpha, cx, cy, 0.8])
    sd = np.array([0.004, 0.0015, 0.05, 0.06, 0.01])
    corr = np.eye(5)
    corr[0, 1] = corr[1, 0] = 0.8
    cov = corr * np.outer(sd, sd)
    n_steps, n_walkers = 1500, 16
    chol = np.linalg.cholesky(cov)
    rho = np.exp(-1 / 12.5)  # AR(1): τ = (1 + ρ)/(1 − ρ) ≈ 25 steps
    chain = np.empty((n_steps, n_walkers, 5))
    z = rng.standard_normal((n_walkers, 5)) * 4  # start dispersed, then relax
    for t in range(n_steps):
        z = rho * z + np.sqrt(1 - rho**2) * rng.standard_normal((n_walkers, 5))
        chain[t] = mean + z @ chol.T
    chain = chain[..., :n_params]
    return chain, chain[_BURN:].reshape(-1, n_params), names[:n_params]


def _example_edges(rng, f_px, alpha, pixel_pitch_mm, reach_deg, cx, cy):
    """Edges on both sides of the centre, green (+ red and blue with a little lateral
    colour), on the model with noise."""
    import pandas as pd

    from measure.model import radius

    k = np.arange(-46, 47)
    theta_deg = 2.0 * k + 0.37
    theta_deg = theta_deg[np.abs(theta_deg) <= min(reach_deg, 95)]
    rows = []
    for ch, lat_um in (("green", 0.0), ("red", 2.0), ("blue", -3.0)):
        th = np.radians(np.abs(theta_deg))
        r_true = radius(th, f_px, alpha) + lat_um * 1e-3 / pixel_pitch_mm * (th / (np.pi / 2)) ** 3
        sigma = 0.04 + 0.03 * (th / (np.pi / 2)) ** 2
        r_obs = r_true + rng.normal(0, sigma)
        s = np.sign(theta_deg) * r_obs
        used = np.abs(theta_deg) < 91.0
        rows.append(pd.DataFrame({
            "k": np.arange(len(theta_deg)), "azimuth_deg": theta_deg,
            "theta_deg": np.abs(theta_deg),
            "r_px": r_obs, "sigma_px": sigma, "residual_px": r_obs - radius(th, f_px, alpha),
            "used": used, "image": "mapping/m00.jpg",
            "channel": ch, "s_px": s, "x_px": cx - s, "y_px": cy + 0.0 * s}))
    return pd.concat(rows, ignore_index=True)


def _example_thumbnail(f_px, alpha, reach_deg, cx, cy) -> ReportImage:
    """The mapping thumbnail: image circle, checker tape along the horizon (1/8 scale)."""
    from measure.model import radius, theta_from_radius

    step = 8.0
    yy, xx = np.mgrid[0:_HEIGHT // 8, 0:_WIDTH // 8]
    sx, sy = step * xx + 3.5, step * yy + 3.5
    rr = np.hypot(sx - cx, sy - cy)
    r_max = radius(np.radians(reach_deg), f_px, alpha)
    img = np.where(rr < r_max, 110, 8).astype(float)
    th_t = np.degrees(rr / f_px)  # rough θ for shading
    img *= np.clip(1.15 - (th_t / 120) ** 2, 0.4, 1.2)
    phi = np.where(sx < cx, 1, -1) * np.degrees(
        np.nan_to_num(theta_from_radius(np.abs(sx - cx), f_px, alpha), nan=np.pi))
    on_tape = (np.abs(sy - cy) < 0.03 * f_px) & (rr < r_max)
    img[on_tape] = np.where(np.floor((phi[on_tape] - 0.37) / 2.0) % 2 == 0, 235, 20)
    return ReportImage(np.clip(img, 0, 255).astype(np.uint8), 3.5, 3.5, step,
                       "mapping/m00.jpg (1/8 scale)")


def _example_mapping_block(samples, edges, alpha, reach_deg) -> dict:
    """The results' mapping block from the samples and the edges."""
    from measure.model import radius
    from measure.results import estimate

    fs, al = samples[:, 0], samples[:, 1]
    r90 = radius(np.pi / 2, fs, al)
    r88 = radius(np.radians(88), fs, al)
    r1 = radius(np.radians(1), fs, al)
    reach_ok = reach_deg >= 90
    green = edges["channel"] == "green"
    return {
        "focal_length_mm": estimate(fs), "alpha": estimate(al),
        "c_mm": estimate(fs / al) if alpha > 0 else None,
        "compression_90": {"square": estimate((r90 - r88) / (2 * r1)) if reach_ok else None,
                           "derivative": estimate(np.cos(al * np.pi / 2))},
        "edges_used": int(edges["used"][green].sum()),
        "edge_residual_rms_px": float(np.sqrt(np.mean(edges["residual_px"][green] ** 2))),
        "edges": "edges.csv", "converged": True,
        "lateral_color_mm": {"red_minus_green": {"80": {"value": 0.0014, "ci68": [0.0012, 0.0016],
                                                        "ci95": [0.0010, 0.0018]}},
                             "blue_minus_green": {"80": {"value": -0.0021,
                                                         "ci68": [-0.0023, -0.0019],
                                                         "ci95": [-0.0025, -0.0017]}}},
    }


def _example_illumination(reach_deg):
    """illumination.csv and the results' values, through the paper's Nikon 8 mm @ f/5.6."""
    import pandas as pd

    t = np.arange(0.0, np.floor(reach_deg * 2) / 2 + 1e-9, 0.5)

    def curve(x):
        base = 1 - 0.03 * (x / 80) ** 4
        return base * (1 - 0.25 / (1 + np.exp(-(x - 89.3) / 0.35)))

    v = curve(t) / curve(0.0)
    half = 0.002 + 0.01 * (t / 90) ** 3
    table = pd.DataFrame({"theta_deg": t, "value": v, "ci68_lo": v - half, "ci68_hi": v + half,
                          "ci95_lo": v - 2 * half, "ci95_hi": v + 2 * half,
                          "left": v * (1 + 0.004 * t / 90), "right": v * (1 - 0.004 * t / 90)})
    relative = {}
    for a in (80.0, 88.0, 90.0, 100.0):
        if a <= reach_deg:
            va = float(np.interp(a, t, v))
            ha = float(np.interp(a, t, half))
            relative[f"{a:g}"] = {"value": va, "ci68": [va - ha, va + ha],
                                  "ci95": [va - 2 * ha, va + 2 * ha]}
        else:
            relative[f"{a:g}"] = None
    return table, relative


def _example_response_and_files(rng, gains):
    """A gamma-like response with residual samples, and the session's file list."""
    codes = np.arange(256.0)
    curves = {ch: np.where((codes > 2) & (codes < 252), (codes / 255) ** g, np.nan)
              for ch, g in (("red", 2.15), ("green", 2.2), ("blue", 2.3))}
    rc = rng.integers(3, 252, 3000).astype(float)
    resid = rng.normal(0, 0.02 + 0.05 * np.exp(-rc / 20), rc.size)
    files = ([FileRecord(f"bracket/b{i:02d}.jpg", f"{rng.integers(2**63):016x}" * 4, "bracket",
                         0.5 / 2**i, "exif") for i in range(7)]
             + [FileRecord("mapping/m00.jpg", f"{rng.integers(2**63):016x}" * 4, "mapping",
                           1 / 60, "manifest", 0.0)]
             + [FileRecord(k, f"{rng.integers(2**63):016x}" * 4, "illumination", 1 / 30,
                           "manifest", -80.0 + 20 * i) for i, k in enumerate(gains)])
    return ResponseInputs(codes, curves, rc, resid, method="debevec1997"), files
