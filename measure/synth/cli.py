"""``measure synth OUT/``: its options (lens, camera, scene, session layout) and the run."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from measure.synth.camera import CAPTURE_KINDS, D1_CAMERA, FILM_SCAN_CAMERA
from measure.synth.lens import PAPER_LENSES, Lens, paper_lens
from measure.synth.scene import Scene, rig_errors
from measure.synth.session import make_session

__all__ = ["configure_parser", "run_from_args"]


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Options of ``measure synth OUT/`` (lens, camera, scene, session layout)."""
    a = parser.add_argument
    a("out", type=Path, help="session folder to write (session.toml, images, truth.json)")
    g = parser.add_argument_group("lens")
    g.add_argument("--paper-lens", choices=sorted(PAPER_LENSES),
                   help="a lens of the paper's tables 4.1/4.2 (its published c, α, falloff)")
    g.add_argument("--f-number", type=float, default=None,
                   help="aperture; with --paper-lens one of its rows (default: its last row)")
    g.add_argument("--f-mm", type=float, default=7.958, help="paraxial focal length, mm")
    g.add_argument("--alpha", type=float, default=0.46, help="signed mapping parameter")
    g.add_argument("--field-stop-deg", type=float, default=91.0, help="field stop half-angle")
    g.add_argument("--falloff-decentre", type=float, nargs=2, default=(0.0, 0.0),
                   metavar=("DX", "DY"), help="falloff centre minus mapping centre, px")
    g.add_argument("--lateral-eps", type=float, default=None,
                   help="lateral colour ε (red f·(1+ε), blue f·(1−ε)); default 0.02 mm at 90°")
    g = parser.add_argument_group("camera")
    g.add_argument("--capture", choices=CAPTURE_KINDS, default=None,
                   help="file format (default jpeg; scan16 for the film-scanned paper lens)")
    g.add_argument("--width", type=int, default=None, help="frame width, px (D1: 2000)")
    g.add_argument("--height", type=int, default=None, help="frame height, px (D1: 1312)")
    g.add_argument("--pitch-mm", type=float, default=None, help="pixel pitch, mm (D1: 0.0118)")
    g.add_argument("--centre-offset", type=float, nargs=2, default=(0.0, 0.0),
                   metavar=("DX", "DY"), help="image centre minus frame centre, px")
    g.add_argument("--roll-deg", type=float, default=0.0, help="horizon angle, +x toward +y")
    g.add_argument("--raw-bits", type=int, default=12, choices=(12, 14), help="DNG bit depth")
    g.add_argument("--read-noise-e", type=float, default=12.0, help="read noise, electrons")
    g.add_argument("--full-well-e", type=float, default=40000.0, help="full well, electrons")
    g.add_argument("--blur-px", type=float, default=0.7, help="Gaussian PSF sigma, px")
    g.add_argument("--supersample", type=int, default=4, help="s of the s×s supersampling")
    g.add_argument("--no-noise", action="store_true", help="no shot or read noise")
    g = parser.add_argument_group("scene")
    g.add_argument("--pupil-offset-mm", type=float, default=0.0,
                   help="entrance pupil ahead (+) of the table centre, mm")
    g.add_argument("--hide-pupil-offset", action="store_true",
                   help="leave pupil_offset_mm out of the manifest (truth.json has it)")
    g.add_argument("--pupil-walk-mm", type=float, default=0.0,
                   help="the pupil's walk with field angle: d + walk·(1 − cos θ), mm")
    g.add_argument("--tilt-deg", type=float, default=0.0,
                   help="camera tilt off horizontal (+ up) for the tape, degrees")
    g.add_argument("--table-error-mm", type=float, default=0.0,
                   help="true table diameter minus the protocol's, mm (not in the manifest)")
    g.add_argument("--tape-scale-error", type=float, default=0.0,
                   help="tape print scale error, relative (0.005: 0.5 %% large)")
    g.add_argument("--phase-deg", type=float, default=0.37, help="table azimuth of edge 0")
    g.add_argument("--unevenness", type=float, default=0.2, help="wall light ±fraction")
    g.add_argument("--flicker", type=float, default=0.03, help="per-image gain ±fraction")
    g.add_argument("--specks", type=int, default=0, help="dark specks on the wall")
    g.add_argument("--glare", type=float, default=0.0, help="glare spots' peak (fraction)")
    g = parser.add_argument_group("session")
    g.add_argument("--no-bracket", action="store_true", help="no bracket series")
    g.add_argument("--mapping-pans", type=float, nargs="*", default=[0.0],
                   help="pans of the checker-tape images, degrees")
    g.add_argument("--illumination-pans", type=float, nargs="*",
                   default=[-60.0, -40.0, -20.0, 0.0, 20.0, 40.0, 60.0],
                   help="pans of the gray-wall images, degrees")
    g.add_argument("--gray", action="store_true", help="render the green channel only")
    g.add_argument("--seed", type=int, default=0, help="noise and flicker seed")
    g.add_argument("--name", default=None, help="session name (default: the folder's)")
    g = parser.add_argument_group("planar board (a [target] + [[board]] session instead)")
    g.add_argument("--board", choices=("chessboard", "charuco"), default=None,
                   help="render board views at random poses through the α model (uses "
                        "--alpha, --field-stop-deg, --width/--height (640×480), --pitch-mm "
                        "(0.005), --blur-px, --supersample, --seed, --name)")
    g.add_argument("--board-corners", type=int, nargs=2, default=(8, 6),
                   metavar=("COLS", "ROWS"), help="inner corners of the board")
    g.add_argument("--board-square-mm", type=float, default=30.0, help="square side, mm")
    g.add_argument("--board-views", type=int, default=10, help="number of views")
    g.add_argument("--board-f-px", type=float, default=None,
                   help="f in px (default: the field stop's circle fills 95 %% of the height)")
    g.add_argument("--board-beyond-90", action="store_true",
                   help="half the views near the rim, past 90° where the stop allows")


def run_from_args(args: argparse.Namespace) -> Path:
    """Build lens, camera and scene from parsed options and write the session.

    Returns the written ``session.toml``."""
    if getattr(args, "board", None):
        return _board_from_args(args)
    if args.paper_lens:
        rows = PAPER_LENSES[args.paper_lens]
        lens = paper_lens(args.paper_lens, args.f_number) if args.f_number else rows[-1]
        base = FILM_SCAN_CAMERA if args.paper_lens == "nikon-6mm" else D1_CAMERA
    else:
        lens = Lens(f_mm=args.f_mm, alpha=args.alpha, field_stop_deg=args.field_stop_deg,
                    f_number=args.f_number or 5.6)
        base = D1_CAMERA
    lens = replace(lens, falloff_decentre_px=tuple(args.falloff_decentre),
                   lateral_color_eps=args.lateral_eps)
    over = {k: v for k, v in (("capture", args.capture), ("width_px", args.width),
                              ("height_px", args.height), ("pixel_pitch_mm", args.pitch_mm))
            if v is not None}
    camera = replace(base, centre_offset_px=tuple(args.centre_offset), roll_deg=args.roll_deg,
                     blur_sigma_px=args.blur_px, supersample=args.supersample,
                     noise=not args.no_noise, raw_bits=args.raw_bits,
                     read_noise_e=args.read_noise_e, full_well_e=args.full_well_e,
                     sensitivity_e=args.full_well_e * 0.8 * 60.0, **over)
    scene = Scene(pupil_offset_mm=args.pupil_offset_mm, phase_deg=args.phase_deg,
                  wall_unevenness=args.unevenness, flicker=args.flicker, specks=args.specks,
                  glare=args.glare, pupil_walk_mm=args.pupil_walk_mm, tilt_deg=args.tilt_deg,
                  pupil_in_manifest=not args.hide_pupil_offset)
    if args.table_error_mm or args.tape_scale_error:
        scene = rig_errors(scene, table_error_mm=args.table_error_mm,
                           tape_scale_error=args.tape_scale_error)
    return make_session(args.out, lens=lens, camera=camera, scene=scene,
                        bracket=not args.no_bracket, mapping_pans_deg=args.mapping_pans,
                        illumination_pans_deg=args.illumination_pans, seed=args.seed,
                        name=args.name,
                        channels=("green",) if args.gray else ("red", "green", "blue"))


def _board_from_args(args: argparse.Namespace) -> Path:
    """``--board``: a rendered [target] + [[board]] session (measure.synth.boards)."""
    import math

    from measure.model import radius
    from measure.synth.boards import BoardRig, make_board_session

    w, h = args.width or 640, args.height or 480
    pitch = args.pitch_mm or 0.005
    f_px = args.board_f_px
    if f_px is None:
        f_px = 0.95 * (h / 2) / float(radius(math.radians(args.field_stop_deg), 1.0, args.alpha))
    rig = BoardRig(f_px=f_px, alpha=args.alpha, stop_deg=args.field_stop_deg,
                   centre_px=((w - 1) / 2 + args.centre_offset[0] + 0.3,
                              (h - 1) / 2 + args.centre_offset[1] + 0.6),
                   size_px=(w, h), inner_corners=tuple(args.board_corners),
                   square_mm=args.board_square_mm, kind=args.board, blur_px=args.blur_px,
                   noise=0.0 if args.no_noise else 0.01, supersample=args.supersample)
    out = make_board_session(args.out, rig, n_views=args.board_views, seed=args.seed,
                             pixel_pitch_mm=pitch, beyond_90=args.board_beyond_90,
                             name=args.name)
    return out / "session.toml"
