"""The paper's tables 4.1 / 4.2 across result folders, and ours beside the paper's."""

from __future__ import annotations

import argparse
import csv
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from measure.model import radius
from measure.report import tables as T

PAPER = Path(__file__).resolve().parents[3] / "shared" / "paper" / "kumler-bauer-2000.txt"
ANGLES = (80.0, 88.0, 90.0, 100.0)
HALF_CI95 = 0.01  # ±1 point, fraction


def _e(v, half=HALF_CI95):
    return {"value": v, "ci68": [v - half / 2, v + half / 2], "ci95": [v - half, v + half]}


def _results(lens, f_number, *, ri, reach_deg, f_mm=8.0, alpha=0.46):
    """A results.json whose numbers are the given relative illuminations and mapping."""
    th = np.radians
    r = lambda a: radius(th(a), f_mm, alpha)  # noqa: E731
    square = (r(90) - r(88)) / (r(1) - r(-1)) if reach_deg >= 90 else None
    rel = {f"{a:g}": (_e(ri[a] / 100) if a <= reach_deg and ri.get(a) is not None else None)
           for a in ANGLES}
    return {"schema": "measure.results/1",
            "session": {"name": lens.lower().replace(" ", "-"), "lens": lens,
                        "f_number": f_number, "pixel_pitch_mm": 0.0118},
            "stages": {"mapping": "ran", "illumination": "ran"},
            "mapping": {"focal_length_mm": _e(f_mm, 0.004), "alpha": _e(alpha, 0.002),
                        "c_mm": _e(f_mm / alpha, 0.02) if alpha > 0 else None,
                        "compression_90": {"square": None if square is None else _e(square, 0.003),
                                           "derivative": _e(float(np.cos(alpha * np.pi / 2)))}},
            "illumination": {"relative": rel, "reach_deg": reach_deg,
                             "curve": "illumination.csv"}}


def _write(folder: Path, results, curve=None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "results.json").write_text(json.dumps(results))
    if curve is not None:
        t, v = curve
        lines = ["theta_deg,value,ci68_lo,ci68_hi,ci95_lo,ci95_hi,left,right"]
        lines += [f"{a},{b},{b - 0.005},{b + 0.005},{b - 0.01},{b + 0.01},{b},{b}"
                  for a, b in zip(t, v, strict=True)]
        (folder / "illumination.csv").write_text("\n".join(lines) + "\n")
    return folder


@pytest.fixture()
def folders(tmp_path):
    """Nikon 8 mm @ f/5.6 (reaches 92°) and Peleng 8 mm @ f/3.5 (reaches 89.6°)."""
    nikon = _write(tmp_path / "nikon", _results("Nikon 8mm f/2.8", 5.6,
                                                ri={80: 97, 88: 95, 90: 74}, reach_deg=92.1))
    t = np.arange(0, 89.6, 0.5)
    v = np.interp(t, [0, 80, 88, 89, 89.5], [1, 0.74, 0.63, 0.59, 0.58])
    peleng = _write(tmp_path / "peleng",
                    _results("Peleng 8mm f/3.5 fisheye", 3.5, ri={80: 74, 88: 63},
                             reach_deg=89.6, f_mm=23.8 * 0.34, alpha=0.34), (t, v))
    return nikon, peleng


def test_tables_in_the_papers_layout(folders):
    tabs = T.build_tables(folders)
    assert tabs.angles_deg == ANGLES
    assert [r.label for r in tabs.rows41] == ["Nikon 8mm f/2.8 @ f/5.6",
                                              "Peleng 8mm f/3.5 fisheye @ f/3.5"]
    nikon, peleng = tabs.rows41
    assert nikon.cells[90.0].text() == "74.0 [73.0, 75.0]"
    assert nikon.cells[100.0].text() == "—"
    # "59 @ 89°": 90° not reached, the field reaches 89.6°: read at floor(reach) = 89°
    c = peleng.cells[90.0]
    assert c.at_deg == 89 and c.value == pytest.approx(59.0)
    assert c.text() == "59.0 [58.0, 60.0] @ 89°"
    assert c.text(interval="none") == "59.0 @ 89°"
    assert peleng.cells[100.0].text() == "—"  # 100° is far beyond the reach: no "@"
    # table 4.2: compression (square ratio) in percent, c = f/α, α
    n42 = tabs.rows42[0]
    r = lambda a: radius(np.radians(a), 8.0, 0.46)  # noqa: E731
    assert n42.compression_pct.value == pytest.approx(100 * (r(90) - r(88)) / (r(1) - r(-1)))
    assert n42.c_mm.value == pytest.approx(8.0 / 0.46)
    # Peleng does not reach 90°: the model's derivative, marked †
    assert tabs.rows42[1].compression_pct.note == "†"


def test_near_rule_is_one_degree():
    curve = {"theta_deg": [0.0, 87.0, 88.0], "value": [1.0, 0.7, 0.6]}
    assert T._near_cell(curve, 90.0, 88.7).value is None  # floor 88 is 2° short: "—"
    assert T._near_cell(curve, 90.0, None).value is None
    assert T._near_cell(curve, 88.0, 87.2).text(interval="none") == "70.0 @ 87°"


def test_negative_alpha_has_no_c(tmp_path):
    res = _results("Coastal Optical 7.45mm", 5.6, ri={80: 88}, reach_deg=93, f_mm=7.45,
                   alpha=-0.12)
    tabs = T.build_tables([_write(tmp_path / "c", res)])
    assert tabs.rows42[0].c_mm.text() == "—"
    assert tabs.rows42[0].alpha.text(digits=3, interval="none") == "-0.120"


@pytest.mark.parametrize("fmt", ["text", "md", "csv", "html"])
def test_formats(folders, fmt):
    out = T.format_tables(T.build_tables(folders), fmt=fmt)
    if fmt != "html":
        assert "59.0 [58.0, 60.0] @ 89°" in out
    if fmt == "text":
        lines = out.splitlines()
        head = next(i for i, ln in enumerate(lines) if ln.startswith("Lens "))
        rule, body = lines[head + 1], lines[head + 2:head + 4]
        assert set(rule) <= {"-", " "}
        assert all(len(b) <= len(rule) for b in body)  # aligned to the rule
        # right-aligned numbers: the 80° column ends at the same place in every row
        ends = {ln.index("]") for ln in body}
        assert len(ends) == 1
    elif fmt == "md":
        assert "| Lens | 80° | 88° | 90° | 100° |" in out and "|:---|---:|" in out
    elif fmt == "csv":
        rows = list(csv.reader(io.StringIO(out)))
        assert rows[0][:3] == ["table", "Lens", "80°"]
        assert {r[0] for r in rows[1:]} >= {"4.1", "4.2", "table"}
    else:
        assert out.startswith('<div class="scroll"><table class="paper">')
        assert "<script" not in out
        # the value with its "@", the interval on a line of its own
        assert '<td class="num">59.0 @ 89°<span class="ci">[58.0, 60.0]</span></td>' in out


def test_bad_folders_give_one_line_errors(tmp_path):
    with pytest.raises(T.TableError, match=r"nowhere: no results.json"):
        T.build_tables([tmp_path / "nowhere"])
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "results.json").write_text("{not json")
    with pytest.raises(T.TableError, match=r"bad/results.json: not valid JSON"):
        T.build_tables([tmp_path / "bad"])
    (tmp_path / "other" ).mkdir()
    (tmp_path / "other" / "results.json").write_text('{"a": 1}')
    with pytest.raises(T.TableError, match="not a measure results document"):
        T.build_tables([tmp_path / "other"])
    with pytest.raises(T.TableError, match="--format must be"):
        T.format_tables(T.Tables((), (), ()), fmt="xlsx")


# --------------------------------------------------------------------------- the paper
def test_paper_tables_are_the_published_numbers():
    t41, t42 = T.PAPER_TABLES["4.1"], T.PAPER_TABLES["4.2"]
    assert len(t41) == 12 and len(t42) == 7
    if not PAPER.is_file():
        pytest.skip(f"paper text not found at {PAPER}")
    text = PAPER.read_text(encoding="utf-8")
    sec41 = text[text.index("4.1 Relative Illumination"):text.index("4.2 Radial Image Mapping")]
    lines41 = [ln for ln in sec41.splitlines() if "@ f/" in ln]
    assert len(lines41) == 12
    for row, line in zip(t41, lines41, strict=True):
        nums = [float(x) for x in re.findall(r"(?<![\d.])(\d+(?:\.\d+)?)(?=%|°|\s|$)",
                                             line.split("@ f/")[1])[1:]]
        want = [v for a, v in sorted(row.values.items()) if v is not None]
        want += [row.at_deg[a] for a in sorted(row.at_deg)]
        assert sorted(nums) == sorted(want), line
        assert f"@ f/{row.f_number:.1f}" in line
    sec42 = text[text.index("<u>Radial Image Mapping</u>"):text.index("ACKNOWLEDGEMENTS")]
    lines42 = [ln for ln in sec42.splitlines() if re.search(r"\tf/\d", ln)]
    assert len(lines42) == 7
    for row, line in zip(t42, lines42, strict=True):
        cells = line.split("\t")
        assert float(cells[3].rstrip("%")) == row.compression_pct
        assert cells[4] == f"{row.c_mm:g}{row.c_flag}"
        assert cells[5] == ("—" if row.alpha is None else f"{row.alpha:g}")


@pytest.mark.parametrize(("lens", "fno", "table", "want"), [
    ("Nikon 8mm f/2.8", 5.6, "4.1", "Nikon MF 8 mm @ f/5.6"),
    ("Nikkor 6 mm f/2.8 fisheye", 5.6, "4.1", "Nikon MF 6 mm @ f/5.6"),
    ("Coastal Optical 7.45mm f/2.8", 2.8, "4.1", "Coastal Optical 7.45 mm @ f/2.8"),
    ("Coastal Optical 4.88 mm", 5.2, "4.2", "Coastal Optical 4.88 mm"),
    ("Sigma 8mm f/4 EX", 8.0, "4.1", "Sigma EX ('99-) 8 mm @ f/8"),
    ("Sigma 8mm f/4 (1998)", 4.0, "4.1", "Sigma (-'98) 8 mm @ f/4"),
    ("Peleng 8mm f/3.5", 3.5, "4.2", "Peleng 8 mm"),
    # the names measure.synth gives the paper's lenses
    ("Sigma 8mm f/4 (-'98)", 8.0, "4.2", "Sigma (-'98) 8 mm"),
    ("Sigma EX 8mm f/4 ('99-)", 4.0, "4.1", "Sigma EX ('99-) 8 mm @ f/4"),
    ("Coastal Optical 7.45mm f/2.8", 5.6, "4.2", "Coastal Optical 7.45 mm"),
    ("Nikon 6mm f/2.8", 5.6, "4.2", "Nikon MF 6 mm"),
])
def test_match_paper_lens(lens, fno, table, want):
    assert T.match_paper_lens(lens, fno, table=table).label == want


def test_match_paper_lens_misses():
    assert T.match_paper_lens("Canon 15mm", 2.8) is None
    assert T.match_paper_lens("Nikon 8mm", 11.0) is None  # no such aperture in 4.1


def test_compare_with_paper_at_the_papers_values(tmp_path, folders):
    out = T.compare_with_paper(T.build_tables(folders))
    rows = [ln for ln in out.splitlines() if ln.startswith("Nikon MF 8 mm @ f/5.6")]
    assert len(rows) == 3
    assert all(re.search(r"\+0\.0\s+yes$", ln) for ln in rows), rows
    peleng90 = [ln for ln in out.splitlines() if ln.startswith("Peleng 8 mm @") and " 90°" in ln]
    assert len(peleng90) == 1 and "59 @ 89°" in peleng90[0] and peleng90[0].endswith("yes")
    alpha = [ln for ln in out.splitlines() if ln.startswith("Nikon MF 8 mm ") and " α " in ln
             and "compression" not in ln]
    assert alpha and alpha[0].rstrip().endswith("yes")
    comp = [ln for ln in out.splitlines() if ln.startswith("Nikon MF 8 mm ")
            and "compression" in ln]
    # the model at the paper's α = 0.46 gives a 75.5 % square, the paper printed 83 %
    assert comp and comp[0].rstrip().endswith("NO; yes against its α")
    assert "Tolerances" in out
    md = T.compare_with_paper(T.build_tables(folders), fmt="md")
    assert "| Lens | Quantity | Ours | Paper | Ours − paper | Within tolerance |" in md


def test_cli(folders, tmp_path, capsys):
    parser = T.configure_parser(argparse.ArgumentParser())
    args = parser.parse_args([str(f) for f in folders] + ["--format", "md"])
    assert T.run_from_args(args) == 0
    out = capsys.readouterr().out
    assert out.startswith("Table 4.1") and "| Nikon 8mm f/2.8 @ f/5.6 |" in out
    dest = tmp_path / "t.txt"
    args = parser.parse_args([str(f) for f in folders] + ["--compare-paper", "-o", str(dest)])
    assert T.run_from_args(args) == 0 and "Kumler & Bauer" in dest.read_text()
    assert T.main([str(tmp_path / "missing")]) == 2
    assert "no results.json" in capsys.readouterr().err
