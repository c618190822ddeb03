"""Regenerate every sample session of sample_data/ (reproducible: fixed seeds).

    python sample_data/make_samples.py [--jobs 2] [--only NAME ...]

- ``nikon-8mm-f5.6/``: the full session the README's first command runs: the Nikon 8 mm
  of the paper at f/5.6 on a Nikon D1 binned 2×2 (1000×656 px at 23.6 µm), JPEG: an
  8-frame bracket (1/2 … 1/250 s nominal), 2 mapping images (pans 0° and 7°), 7
  illumination pans (−60 … 60°), slight roll and centre offset.
- ``paper/<lens>-f<N>/``: the 12 rows of the paper's table 4.1 (lenses of
  :data:`measure.synth.PAPER_LENSES`). The mapping images of each lens sit in the session
  at table 4.2's aperture; the other aperture's session reuses them
  (``reuse.mapping``). JPEG sessions reuse the D1 response of ``nikon-8mm-f5.6``; the
  film-scanned Nikon 6 mm has its own bracket. Five illumination pans (−40 … 40°) each.

Sizes are kept small (≤ 20 MB in all): binned frames; the film scan at 675 dpi (a third of
the paper's 2700 dpi), gray, the scanner's 12-bit codes in 16-bit deflated TIFFs.
Each session's ``truth.json`` sits beside its ``session.toml``.
"""

from __future__ import annotations

import argparse
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

from measure import synth as S

HERE = Path(__file__).resolve().parent

#: A Nikon D1 binned 2×2 (the paper's camera: 2000×1312 px at 11.8 µm).
D1_BINNED = S.Camera(width_px=1000, height_px=656, pixel_pitch_mm=0.0236, capture="jpeg",
                     full_well_e=4 * 40000.0, sensitivity_e=4 * 40000.0 * 0.8 * 60.0,
                     read_noise_e=24.0, model="Nikon D1")
#: Kodak Ektapress PJ100 scanned by a Polaroid SprintScan 35 at 675 dpi (2700/4).
FILM_SCAN = S.Camera(width_px=957, height_px=638, pixel_pitch_mm=25.4 / 675, capture="scan16",
                     full_well_e=60000.0, sensitivity_e=60000.0 * 0.8 * 60.0, read_noise_e=40.0,
                     model="Kodak Ektapress PJ100 + Polaroid SprintScan 35")

#: table 4.2's aperture per lens: the session that holds the lens's mapping images.
MAPPING_APERTURE = {"coastal-7.45mm": 5.6, "coastal-4.88mm": 5.2, "nikon-8mm": 5.6,
                    "nikon-6mm": 5.6, "peleng-8mm": 3.5, "sigma-8mm-1998": 8.0,
                    "sigma-ex-8mm-1999": 8.0}
#: per-lens image centre offsets (binned px) and roll (deg). The Coastal 7.45 mm and the
#: Peleng circles are wider than the D1 frame: the offset lets one side of the horizon
#: reach the angles the paper reports (90° and 89°) while the other side is cut.
PLACEMENT = {"coastal-7.45mm": ((-16.0, 1.5), 0.4), "coastal-4.88mm": ((2.5, -1.8), -0.6),
             "nikon-8mm": ((3.2, -2.1), 0.8), "nikon-6mm": ((4.0, 3.0), -0.5),
             "peleng-8mm": ((-13.0, 2.0), 0.3), "sigma-8mm-1998": ((1.7, 2.4), -0.9),
             "sigma-ex-8mm-1999": ((-2.2, -1.4), 0.5)}
PAPER_PANS = (-40.0, -20.0, 0.0, 20.0, 40.0)


def _jobs():
    """(name, kwargs for make_session) of every sample session."""
    jobs = []
    lens = S.paper_lens("nikon-8mm", 5.6)
    (dx, dy), roll = PLACEMENT["nikon-8mm"]
    cam = replace(D1_BINNED, centre_offset_px=(dx, dy), roll_deg=roll)
    jobs.append(("nikon-8mm-f5.6", dict(
        lens=lens, camera=cam, scene=S.Scene(), bracket=True, mapping_pans_deg=(0.0, 7.0),
        illumination_pans_deg=(-60, -40, -20, 0, 20, 40, 60), seed=1,
        name="nikon-8mm-f5.6")))
    seed = 100
    for key, rows in S.PAPER_LENSES.items():
        (dx, dy), roll = PLACEMENT[key]
        film = key == "nikon-6mm"
        base = FILM_SCAN if film else D1_BINNED
        cam = replace(base, centre_offset_px=(dx, dy), roll_deg=roll)
        n_map = MAPPING_APERTURE[key]
        for lens in rows:
            seed += 1
            name = f"{key}-f{lens.f_number:g}"
            reuse = {}
            if not film:
                reuse["response"] = "../../nikon-8mm-f5.6"
            if abs(lens.f_number - n_map) > 1e-9:
                reuse["mapping"] = f"../{key}-f{n_map:g}"
            jobs.append((f"paper/{name}", dict(
                lens=lens, camera=cam, scene=S.Scene(phase_deg=0.37 + (0.11 * seed) % 1.3),
                bracket=film, mapping_pans_deg=(0.0,) if "mapping" not in reuse else (),
                illumination_pans_deg=PAPER_PANS, seed=seed, name=name, reuse=reuse or None,
                channels=("green",) if film else ("red", "green", "blue"))))
    return jobs


def _make(job):
    rel, kw = job
    out = HERE / rel
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    S.make_session(out, **kw)
    return rel, time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--only", nargs="*", default=None,
                   help="session paths (e.g. paper/nikon-6mm-f5.6)")
    args = p.parse_args(argv)
    jobs = [j for j in _jobs() if not args.only or j[0] in args.only]
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as ex:
        for rel, dt in ex.map(_make, jobs):
            print(f"{rel}: {dt:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
