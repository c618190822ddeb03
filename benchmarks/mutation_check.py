"""Mutation check of the tests that guard the published numbers (issue 19).

Five deliberate defects, each applied to a fresh copy of the tree (a ``git worktree`` of
HEAD, so the checkout in use is never touched); for each, the tests named here must fail.
Prints one line per defect: the tests that caught it, or MISSED.

    python benchmarks/mutation_check.py [--keep]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# (name, file, pattern, replacement, tests that should catch it)
MUTATIONS = [
    ("pupil offset sign flipped", "measure/mapping/forward.py",
     r"np\.cos\(phi_rad\) - pupil_offset_mm", "np.cos(phi_rad) + pupil_offset_mm",
     ["measure/mapping/forward.py", "tests/mapping", "tests/test_robustness.py::test_fast_case"]),
    ("quality gate disabled", "measure/mapping/summary.py",
     r"^MAX_RMS_SQUARES = [0-9.]+", "MAX_RMS_SQUARES = 1e9",
     ["tests/mapping/test_quality_gate.py",
      "tests/test_robustness.py::test_mis_indexed_tape_fails_loudly"]),
    ("interval widths x3", "measure/results.py",
     r"    return \{\"value\": float\(q\[0\]\), \"ci68\"",
     "    q = q[0] + 3 * (q - q[0])\n    return {\"value\": float(q[0]), \"ci68\"",
     ["tests/mapping/test_coverage.py", "tests/test_pipeline.py::test_run_follows_the_contract",
      "tests/illumination"]),
    ("RI extrapolated past the stop", "measure/illumination/profile.py",
     r"^STOP_TOLERANCE_DEG = [0-9.]+$|^MAX_EXTRAPOLATION_DEG = [0-9.]+$", "{name} = 30.0",
     ["tests/test_pipeline.py::test_run_follows_the_contract", "tests/illumination",
      "tests/test_robustness.py::test_fast_case"]),
    ("response curve bent by 2 %", "measure/response/solve.py",
     r"        e = self\.exposure\[channel\]\n",
     "        e = self.exposure[channel]\n"
     "        e = e * (1 + 0.02 * np.linspace(0, 1, e.size))\n",
     ["tests/response/test_response.py", "tests/test_pipeline.py::test_run_follows_the_contract"]),
]


def _worktree(tmp: Path) -> Path:
    wt = tmp / "tree"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(wt), "HEAD"],
                   check=True, capture_output=True)
    return wt


def _apply(wt: Path, file: str, pattern: str, repl: str) -> None:
    p = wt / file
    text = p.read_text()
    def sub(m):  # "{name}" stands for the name being assigned
        return repl.replace("{name}", m.group(0).split(" = ")[0])
    new, n = re.subn(pattern, sub, text, count=0 if "|" in pattern else 1, flags=re.M)
    if n < 1:
        raise SystemExit(f"mutation pattern not found in {file}: {pattern}")
    p.write_text(new)


def _failed_tests(wt: Path, tests: list[str]) -> list[str]:
    env = dict(os.environ, PYTHONPATH=str(wt))
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "--doctest-modules", "-x", "-rf", *tests], cwd=wt, env=env,
                       capture_output=True, text=True)
    return [ln.split()[1] for ln in r.stdout.splitlines() if ln.startswith("FAILED ")] or (
        [f"pytest exit {r.returncode}"] if r.returncode not in (0, 5) else [])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=None, help="substring of a mutation's name")
    args = ap.parse_args(argv)
    missed = 0
    with tempfile.TemporaryDirectory() as tmp:
        for name, file, pat, repl, tests in MUTATIONS:
            if args.only and args.only not in name:
                continue
            wt = _worktree(Path(tmp) / re.sub(r"\W+", "-", name))
            try:
                _apply(wt, file, pat, repl)
                failed = _failed_tests(wt, tests)
            finally:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(wt)],
                               capture_output=True)
            missed += not failed
            print(f"{name:<32} {'caught by ' + ', '.join(failed) if failed else 'MISSED'}",
                  flush=True)
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
