"""The stage cache's whole-run replay and code version (measure.cache), without a run."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from measure import cache as C
from measure.session import load_session
from measure.store import ImageStore

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "nikon-8mm-f5.6"


def _key(folder: Path, session_dir: Path, **options):
    c = C.StageCache(folder / ".cache", enabled=True)
    return c, C.run_key(c, load_session(session_dir), options, ImageStore().sha256)


def test_replay_restores_what_the_run_wrote(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    c, key = _key(out, SAMPLE, seed=0)
    assert c.replay(key, out) is None  # nothing remembered yet
    since = time.time()
    (out / "report.html").write_text("<html>page</html>")
    (out / "edges.csv").write_text("k,theta_deg\n1,2.0\n")
    results = {"stages": {"ingest": "ran", "mapping": "cached", "points": "skipped: none"}}
    c.remember_run(key, out, results, ("report.html", "edges.csv", "points.csv"), since=since)
    (out / "report.html").write_text("damaged")
    (out / "edges.csv").unlink()
    c2, key2 = _key(out, SAMPLE, seed=0)
    assert key2 == key
    doc = c2.replay(key2, out)
    assert doc["stages"] == {"ingest": "cached", "mapping": "cached", "points": "skipped: none"}
    assert (out / "report.html").read_text() == "<html>page</html>"
    assert (out / "edges.csv").read_text().startswith("k,theta_deg")
    assert not (out / "points.csv").exists()


def test_the_run_key_follows_every_image_the_manifest_and_the_options(tmp_path):
    session = tmp_path / "s"
    shutil.copytree(SAMPLE, session)
    _, base = _key(tmp_path, session, seed=0)
    assert _key(tmp_path, session, seed=1)[1] != base
    wall = sorted((session / "illumination").iterdir())[-1]
    wall.write_bytes(wall.read_bytes() + b"\0")
    _, changed = _key(tmp_path, session, seed=0)
    assert changed != base
    toml = session / "session.toml"
    toml.write_text(toml.read_text().replace('f_number = 5.6', 'f_number = 8.0'))
    assert _key(tmp_path, session, seed=0)[1] not in (base, changed)


def test_disabled_cache_never_replays(tmp_path):
    c = C.StageCache(tmp_path / ".cache", enabled=False)
    key = C.run_key(c, load_session(SAMPLE), {}, ImageStore().sha256)
    c.remember_run(key, tmp_path, {"stages": {}}, ("report.html",), since=0.0)
    assert c.replay(key, tmp_path) is None


def test_code_version_is_memoised_by_the_files_stat(tmp_path, monkeypatch):
    v = C._code_version(tmp_path)
    assert (tmp_path / C._VERSION_MEMO).is_file()
    read = []
    monkeypatch.setattr(Path, "read_bytes", lambda self: read.append(self) or b"")
    assert C._code_version(tmp_path) == v and read == []  # only stats, no file read
    assert C._code_version(None) != v  # without the memo: every file read (here empty)
    assert len(read) > 10
