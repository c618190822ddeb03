"""Start-up: ``measure --help`` and a cached re-run of an unchanged session, each as a fresh
process, import none of the heavy libraries (matplotlib, pandas, SciPy, emcee,
scikit-image, Dask, not even numpy): the re-run replays the last run's outputs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "nikon-8mm-f5.6"

HEAVY = ("matplotlib", "pandas", "scipy", "emcee", "skimage", "dask", "corner", "cv2",
         "numpy")  # numpy alone is 0.1-0.17 s of a 0.3 s replay

_PROBE = """
import sys
from measure import cli
try:
    code = cli.main(sys.argv[1:])
except SystemExit as exc:  # --help
    code = exc.code
heavy = sorted({m.split('.')[0] for m in sys.modules} & set(%r))
print("HEAVY", ",".join(heavy), "EXIT", code)
"""


def _probe(*argv: str) -> tuple[list[str], int]:
    proc = subprocess.run([sys.executable, "-c", _PROBE % (HEAVY,), *argv],
                          capture_output=True, text=True, timeout=600)
    line = [x for x in proc.stdout.splitlines() if x.startswith("HEAVY")][-1].split()
    heavy = [] if line[1] == "EXIT" else line[1].split(",")
    return heavy, int(line[-1])


def test_help_imports_nothing_heavy():
    for argv in (["--help"], ["run", "--help"], ["bench", "--help"]):
        heavy, code = _probe(*argv)
        assert heavy == [] and code == 0, (argv, heavy)


def test_a_cached_rerun_replays_without_heavy_imports(pipeline_report):
    out = pipeline_report.parent
    # once more through the command first: on a tree being edited the code version may
    # have changed since the fixture ran (then this run recomputes and remembers)
    assert _probe("run", str(SAMPLE), "--out", str(out), "-q")[1] == 0
    before = (out / "report.html").read_bytes()
    (out / "report.html").write_text("damaged")  # a replay checks every output it wrote
    heavy, code = _probe("run", str(SAMPLE), "--out", str(out), "-q")
    assert code == 0 and heavy == []
    doc = json.loads((out / "results.json").read_text())
    assert set(doc["stages"].values()) == {"cached"}
    assert (out / "report.html").read_bytes() == before


#: a run that computes every stage imports none of these: SciPy (1.2 s of CPU to import,
#: 2.2 s of GIL-held time in a cold run's profile) and pandas (0.5 s) were replaced by
#: measure.numerics and measure.table; matplotlib and Dask were never a run's
COLD_RUN_FREE_OF = ("scipy", "pandas", "matplotlib", "dask")


def test_a_cold_run_computes_every_stage_without_scipy_or_pandas(tmp_path):
    probe = _PROBE.replace("set(%r)", f"set({COLD_RUN_FREE_OF!r})")
    proc = subprocess.run([sys.executable, "-c", probe, "run", str(SAMPLE), "--out",
                           str(tmp_path / "out"), "--no-cache", "-q"],
                          capture_output=True, text=True, timeout=600)
    line = [x for x in proc.stdout.splitlines() if x.startswith("HEAVY")][-1].split()
    assert line[1] == "EXIT" and line[-1] == "0", (line, proc.stderr[-2000:])
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    assert set(doc["stages"].values()) == {"ran"}
