"""session.toml and protocol loading (CONTRACT.md v1): good manifests, defaults, and every
bad manifest giving its one-line named error."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from measure.errors import ManifestError, MeasureError
from measure.session import (
    PointsSpec,
    Protocol,
    Shot,
    bundled_protocols,
    load_protocol,
    load_session,
)

FILES = ["bracket/b00.jpg", "bracket/b01.jpg", "mapping/m00.jpg", "mapping/m01.jpg",
         "illumination/w00.jpg", "illumination/w01.jpg", "illumination/w02.jpg",
         "stars.csv", "sky.jpg"]

GOOD = """\
schema = 1
name = "nikon-8mm-f5.6"
protocol = "kumler-bauer-2000"

[camera]
model = "Nikon D1"
pixel_pitch_mm = 0.0118
kind = "digital"

[lens]
model = "Nikon 8mm f/2.8"
f_number = 5.6

[setup]
pupil_offset_mm = 1.5

[[bracket]]
file = "bracket/b00.jpg"
exposure_s = 0.5

[[bracket]]
file = "bracket/b01.jpg"
exposure_s = 0.25

[[mapping]]
file = "mapping/m00.jpg"
rotation_deg = 0.0

[[mapping]]
file = "mapping/m01.jpg"
rotation_deg = 10.0
exposure_s = 0.016666666666666666

[[illumination]]
file = "illumination/w00.jpg"
rotation_deg = -90.0
exposure_s = 0.03333333333333333

[[illumination]]
file = "illumination/w01.jpg"
rotation_deg = 0

[[illumination]]
file = "illumination/w02.jpg"
rotation_deg = 90.0

[[points]]
file = "stars.csv"
image = "sky.jpg"
"""


def make_session(folder: Path, text: str = GOOD, files=FILES) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for f in files:
        p = folder / f
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
    (folder / "session.toml").write_text(text, encoding="utf-8")
    return folder


@pytest.fixture
def good(tmp_path) -> Path:
    return make_session(tmp_path / "lens-a")


def test_good_session(good):
    s = load_session(good)
    assert s.root == good.resolve() and s.manifest_path == good.resolve() / "session.toml"
    assert s.name == "nikon-8mm-f5.6"
    assert isinstance(s.protocol, Protocol) and s.protocol.name == "kumler-bauer-2000"
    assert s.protocol.table_diameter_m == 1.05 and s.protocol.square_deg == 2.0
    assert s.protocol.report_angles_deg == (80.0, 88.0, 90.0, 100.0)
    assert s.protocol.channel == "green" and s.protocol.compression_angle_deg == 90.0
    assert s.camera_model == "Nikon D1" and s.pixel_pitch_mm == 0.0118
    assert s.camera_kind == "digital" and s.lens_model == "Nikon 8mm f/2.8"
    assert s.f_number == 5.6 and s.pupil_offset_mm == 1.5
    assert s.reuse_response is None and s.reuse_mapping is None
    assert [x.file for x in s.bracket] == ["bracket/b00.jpg", "bracket/b01.jpg"]
    assert s.bracket[1] == Shot("bracket", 2, "bracket/b01.jpg", good.resolve() / "bracket/b01.jpg",
                                0.25, None)
    assert [x.rotation_deg for x in s.illumination] == [-90.0, 0.0, 90.0]
    assert isinstance(s.illumination[1].rotation_deg, float)
    assert s.illumination[1].exposure_s is None
    assert s.mapping[1].exposure_s == pytest.approx(1 / 60)
    assert s.mapping[1].label == "[[mapping]] #2 (mapping/m01.jpg)"
    assert s.points == (PointsSpec(1, "stars.csv", good.resolve() / "stars.csv", "sky.jpg",
                                   good.resolve() / "sky.jpg"),)
    assert s.notes == ()
    assert len(s.shots) == 7 and len(s.image_paths()) == 8


def test_defaults(tmp_path):
    text = ('schema = 1\nprotocol = "kumler-bauer-2000"\n'
            '[camera]\npixel_pitch_mm = 0.0118\n')
    s = load_session(make_session(tmp_path / "my-folder", text, []))
    assert s.name == "my-folder"  # name defaults to the folder's name
    assert s.camera_kind == "digital" and s.pupil_offset_mm == 0.0
    assert s.f_number is None and s.lens_model is None and s.camera_model is None
    assert s.bracket == s.mapping == s.illumination == () and s.points == ()


def test_manifest_path_accepted_and_film_scan(tmp_path):
    text = GOOD.replace('kind = "digital"', 'kind = "film-scan"')
    folder = make_session(tmp_path / "scan", text)
    s = load_session(folder / "session.toml")
    assert s.camera_kind == "film-scan"


def test_unknown_keys_tolerated_with_note(tmp_path):
    text = GOOD.replace("[lens]\n", "[lens]\ncolour = \"black\"\n") + "\n[future]\nx = 1\n"
    text = text.replace('file = "bracket/b01.jpg"\n', 'file = "bracket/b01.jpg"\niso = 200\n')
    s = load_session(make_session(tmp_path / "s", text))
    joined = " | ".join(s.notes)
    assert "colour in [lens]" in joined and "future in the top level" in joined
    assert "iso in [[bracket]] #2 (bracket/b01.jpg)" in joined


def test_reuse_paths(tmp_path):
    ref = make_session(tmp_path / "d1-reference")
    other = make_session(tmp_path / "other")
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "response.csv").write_text("code,green\n0,0\n")
    (tmp_path / "old" / "results.json").write_text("{}")
    text = GOOD.replace("[setup]", '[reuse]\nresponse = "../d1-reference"\n'
                                   'mapping = "../old/results.json"\n\n[setup]')
    s = load_session(make_session(tmp_path / "s", text))
    assert s.reuse_response == ref.resolve() and s.reuse_response_kind == "session"
    assert s.reuse_mapping == (tmp_path / "old" / "results.json").resolve()
    assert s.reuse_mapping_kind == "file"
    text = GOOD.replace("[setup]", '[reuse]\nresponse = "../old/response.csv"\n'
                                   'mapping = "../other"\n\n[setup]')
    s = load_session(make_session(tmp_path / "t", text))
    assert s.reuse_mapping == other.resolve()
    assert s.reuse_response.name == "response.csv"


def test_protocol_by_path_and_bundled(tmp_path):
    folder = make_session(tmp_path / "s", GOOD.replace('"kumler-bauer-2000"', '"my.toml"'))
    shutil.copy(bundled_protocols()["kumler-bauer-2000"], folder / "my.toml")
    s = load_session(folder)
    assert s.protocol.source == str((folder / "my.toml").resolve())
    assert "kumler-bauer-2000" in bundled_protocols()
    p = load_protocol("kumler-bauer-2000")
    assert p.table_radius_mm == pytest.approx(525.0)


def test_protocol_walk_prior_reaches_the_rig_priors(tmp_path):
    """pupil_walk_prior_mm: the bundled 5 mm, a protocol's own, 0 (never fitted)."""
    folder = make_session(tmp_path / "s", GOOD.replace('"kumler-bauer-2000"', '"my.toml"'))
    text = bundled_protocols()["kumler-bauer-2000"].read_text()
    (folder / "my.toml").write_text(text)
    assert load_session(folder).rig_priors()["pupil_walk_sd_mm"] == 5.0
    for sd in (2.5, 0.0):
        (folder / "my.toml").write_text(text.replace("pupil_walk_prior_mm = 5.0",
                                                     f"pupil_walk_prior_mm = {sd}"))
        assert load_session(folder).rig_priors()["pupil_walk_sd_mm"] == sd
    from measure.mapping.rig import RigPriors

    assert RigPriors(**load_session(folder).rig_priors()).pupil_walk_sd_mm == 0.0


def test_bundled_protocol_resolves_from_installed_resources(monkeypatch, tmp_path):
    """The wheel installs protocols/ as measure/_protocols: importlib.resources finds it."""
    import measure.session as ms

    fake = tmp_path / "_protocols"
    fake.mkdir()
    src = Path(ms.__file__).resolve().parent.parent / "protocols" / "kumler-bauer-2000.toml"
    (fake / "kumler-bauer-2000.toml").write_text(
        src.read_text().replace("tape_height_mm = 18.0", "tape_height_mm = 19.0"))

    class Files:
        def __truediv__(self, other):
            return fake if other == "_protocols" else None

    monkeypatch.setattr(ms.resources, "files", lambda pkg: Files())
    assert load_protocol("kumler-bauer-2000").tape_height_mm == 19.0


def _rep(old, new):
    return lambda t: t.replace(old, new, 1)


BAD_MANIFESTS = [
    # (id, edit of GOOD, regex the message must match)
    ("no-rotation", _rep("rotation_deg = 90.0\n", ""),
     r"^session\.toml: \[\[illumination\]\] #3 \(illumination/w02\.jpg\) has no rotation_deg$"),
    ("negative-pitch", _rep("pixel_pitch_mm = 0.0118", "pixel_pitch_mm = -0.01"),
     r"^session\.toml: camera\.pixel_pitch_mm must be > 0 \(got -0\.01\)$"),
    ("zero-pitch", _rep("pixel_pitch_mm = 0.0118", "pixel_pitch_mm = 0"),
     r"camera\.pixel_pitch_mm must be > 0 \(got 0\)"),
    ("pitch-in-um", _rep("pixel_pitch_mm = 0.0118", "pixel_pitch_mm = 11.8"),
     r"camera\.pixel_pitch_mm must be ≤ 1 mm"),
    ("missing-pitch", _rep("pixel_pitch_mm = 0.0118\n", ""),
     r"session\.toml: camera\.pixel_pitch_mm is missing"),
    ("no-camera", lambda t: t.replace('[camera]\nmodel = "Nikon D1"\npixel_pitch_mm = 0.0118\n'
                                      'kind = "digital"\n', ""),
     r"session\.toml: \[camera\] is missing"),
    ("unknown-schema", _rep("schema = 1", "schema = 2"),
     r"session\.toml: unknown schema 2"),
    ("schema-string", _rep("schema = 1", 'schema = "1"'),
     r"session\.toml: unknown schema '1'"),
    ("no-schema", _rep("schema = 1\n", ""), r"session\.toml: schema is missing"),
    ("missing-file", _rep('"mapping/m01.jpg"', '"mapping/m09.jpg"'),
     r"session\.toml: \[\[mapping\]\] #2 \(mapping/m09\.jpg\) file not found"),
    ("outside-dotdot", _rep('"mapping/m01.jpg"', '"../elsewhere/m01.jpg"'),
     r"\[\[mapping\]\] #2 \(\.\./elsewhere/m01\.jpg\) is outside the session folder"),
    ("outside-absolute", _rep('"mapping/m01.jpg"', '"/etc/hostname"'),
     r"\[\[mapping\]\] #2 \(/etc/hostname\) is outside the session folder"),
    ("duplicate", _rep('"illumination/w01.jpg"', '"illumination/w00.jpg"'),
     r"\[\[illumination\]\] #2 \(illumination/w00\.jpg\) repeats \[\[illumination\]\] #1"),
    ("duplicate-across", _rep('"mapping/m00.jpg"', '"./bracket/b00.jpg"'),
     r"\[\[mapping\]\] #1 \(\./bracket/b00\.jpg\) repeats \[\[bracket\]\] #1"),
    ("string-number", _rep("exposure_s = 0.25", 'exposure_s = "1/4"'),
     r"\[\[bracket\]\] #2 \(bracket/b01\.jpg\) exposure_s must be a number, not a string "
     r"\(got '1/4'\)"),
    ("bool-number", _rep("f_number = 5.6", "f_number = true"),
     r"session\.toml: lens\.f_number must be a number, not a boolean \(got true\)"),
    ("bool-rotation", _rep("rotation_deg = 10.0", "rotation_deg = false"),
     r"\[\[mapping\]\] #2 \(mapping/m01\.jpg\) rotation_deg must be a number, not a boolean"),
    ("nan", _rep("pupil_offset_mm = 1.5", "pupil_offset_mm = nan"),
     r"setup\.pupil_offset_mm must be a finite number"),
    ("pupil-off-table", _rep("pupil_offset_mm = 1.5", "pupil_offset_mm = 600"),
     r"setup\.pupil_offset_mm must lie within the table"),
    ("negative-exposure", _rep("exposure_s = 0.5", "exposure_s = -0.125"),
     r"\[\[bracket\]\] #1 \(bracket/b00\.jpg\) exposure_s must be > 0 \(got -0\.125\)"),
    ("rotation-range", _rep("rotation_deg = 90.0", "rotation_deg = 900.0"),
     r"\[\[illumination\]\] #3 \(illumination/w02\.jpg\) rotation_deg must lie within ±360"),
    ("unknown-protocol", _rep('"kumler-bauer-2000"', '"kumler-bauer-1999"'),
     r"session\.toml: protocol: unknown protocol 'kumler-bauer-1999' \(bundled: "
     r"kumler-bauer-2000"),
    ("protocol-path-missing", _rep('"kumler-bauer-2000"', '"protocols/mine.toml"'),
     r"session\.toml: protocol: protocol file 'protocols/mine\.toml' not found"),
    ("no-protocol", _rep('protocol = "kumler-bauer-2000"\n', ""),
     r"session\.toml: protocol is missing"),
    ("syntax", _rep("[camera]", "[camera"),
     r"^session\.toml: TOML syntax error: .*line 5"),
    ("bad-kind", _rep('kind = "digital"', 'kind = "film"'),
     r"camera\.kind must be one of 'digital', 'film-scan' \(got 'film'\)"),
    ("empty-name", _rep('name = "nikon-8mm-f5.6"', 'name = ""'),
     r"session\.toml: name must not be empty"),
    ("name-number", _rep('name = "nikon-8mm-f5.6"', "name = 5"),
     r"session\.toml: name must be a string \(got an integer 5\)"),
    ("no-file", _rep('file = "mapping/m01.jpg"\n', ""),
     r"session\.toml: \[\[mapping\]\] #2 has no file$"),
    ("file-number", _rep('file = "mapping/m01.jpg"', "file = 3"),
     r"\[\[mapping\]\] #2 file must be a string \(got an integer 3\)"),
    ("file-is-folder", _rep('"mapping/m01.jpg"', '"mapping"'),
     r"\[\[mapping\]\] #2 \(mapping\) is not a file"),
    ("section-not-array",
     lambda t: t.replace('[[points]]\nfile = "stars.csv"\nimage = "sky.jpg"\n', "")
     .replace("schema = 1\n", 'schema = 1\npoints = "stars.csv"\n'),
     r"^session\.toml: points must be an array of tables, written \[\[points\]\] "
     r"\(got a string\)$"),
    ("table-as-array", lambda t: t.replace("[camera]", "[[camera]]"),
     r"session\.toml: \[camera\] must be a table \(got an array"),
    ("bad-f-number", _rep("f_number = 5.6", "f_number = 0.1"),
     r"lens\.f_number must be between 0\.5 and 256 \(got 0\.1\)"),
    ("reuse-missing", _rep("[setup]", '[reuse]\nresponse = "../nowhere"\n[setup]'),
     r"session\.toml: reuse\.response = '\.\./nowhere' not found"),
    ("reuse-not-session", _rep("[setup]", '[reuse]\nmapping = "mapping"\n[setup]'),
     r"session\.toml: reuse\.mapping = 'mapping' is a folder without a session\.toml"),
    ("reuse-wrong-file", _rep("[setup]", '[reuse]\nmapping = "stars.csv"\n[setup]'),
     r"reuse\.mapping = 'stars\.csv' is neither a session folder nor a results\.json"),
    ("reuse-self", _rep("[setup]", '[reuse]\nmapping = "."\n[setup]'),
     r"reuse\.mapping = '\.' is this session itself"),
    ("points-missing", _rep('file = "stars.csv"', 'file = "stars2.csv"'),
     r"\[\[points\]\] #1 \(stars2\.csv\) file not found"),
    ("points-image-missing", _rep('image = "sky.jpg"', 'image = "sky2.jpg"'),
     r"\[\[points\]\] #1 \(stars\.csv\) image file not found"),
]


@pytest.mark.parametrize(("edit", "pattern"), [c[1:] for c in BAD_MANIFESTS],
                         ids=[c[0] for c in BAD_MANIFESTS])
def test_bad_manifest(tmp_path, edit, pattern):
    folder = make_session(tmp_path / "s", edit(GOOD))
    with pytest.raises(MeasureError, match=pattern) as info:
        load_session(folder)
    assert isinstance(info.value, ManifestError)
    assert "\n" not in str(info.value)


def test_absolute_path_inside_session(tmp_path):
    folder = make_session(tmp_path / "s")
    inside = str((folder / "mapping" / "m01.jpg").resolve())
    s = load_session(make_session(folder, GOOD.replace('"mapping/m01.jpg"', f'"{inside}"')))
    assert s.mapping[1].path == Path(inside)


SAMPLE_DATA = Path(__file__).resolve().parents[1] / "sample_data"
SAMPLES = sorted(SAMPLE_DATA.rglob("session.toml"))


@pytest.mark.parametrize("manifest", SAMPLES or [None],
                         ids=[p.parent.relative_to(SAMPLE_DATA).as_posix() for p in SAMPLES]
                         or ["none"])
def test_sample_sessions_load(manifest):
    """Every committed sample session passes validation (the renderer writes the contract)."""
    assert manifest is not None, f"no sample sessions committed under {SAMPLE_DATA}"
    s = load_session(manifest.parent)
    assert s.notes == (), s.notes
    assert s.shots or s.points or s.reuse_mapping


def test_not_a_session_folder(tmp_path):
    with pytest.raises(ManifestError, match=r"no session\.toml \(not a session folder\)"):
        load_session(tmp_path)
    with pytest.raises(ManifestError, match=r"session folder not found"):
        load_session(tmp_path / "nope")


def test_manifest_not_utf8(tmp_path):
    folder = make_session(tmp_path / "s")
    (folder / "session.toml").write_bytes(b"schema = 1\nname = \"\xff\xfe\"\n")
    with pytest.raises(ManifestError, match=r"session\.toml: not UTF-8"):
        load_session(folder)


BAD_PROTOCOLS = [
    ("square", ("square_deg = 2.0", "square_deg = -2.0"), r"bad\.toml: square_deg must be > 0"),
    ("channel", ('channel = "green"', 'channel = "yellow"'), r"bad\.toml: channel must be one of"),
    ("angles", ("[80.0, 88.0, 90.0, 100.0]", "[90.0, 80.0]"),
     r"bad\.toml: report_angles_deg must be increasing"),
    ("angles-type", ("[80.0, 88.0, 90.0, 100.0]", '["80"]'),
     r"bad\.toml: report_angles_deg\[0\] must be a number, not a string"),
    ("diameter-missing", ("table_diameter_m = 1.05", ""),
     r"bad\.toml: table_diameter_m is missing"),
    ("schema", ("schema = 1", "schema = 3"), r"bad\.toml: unknown schema 3"),
    ("walk-prior", ("pupil_walk_prior_mm = 5.0", "pupil_walk_prior_mm = -1.0"),
     r"bad\.toml: pupil_walk_prior_mm"),
]


@pytest.mark.parametrize(("change", "pattern"), [c[1:] for c in BAD_PROTOCOLS],
                         ids=[c[0] for c in BAD_PROTOCOLS])
def test_bad_protocol(tmp_path, change, pattern):
    text = bundled_protocols()["kumler-bauer-2000"].read_text()
    assert change[0] in text
    (tmp_path / "bad.toml").write_text(text.replace(change[0], change[1], 1))
    with pytest.raises(ManifestError, match=pattern):
        load_protocol("bad.toml", relative_to=tmp_path)


def test_session_files_unchanged(good):
    import hashlib

    def digest():
        return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(good.rglob("*"))
                if p.is_file()}

    before = digest()
    load_session(good)
    assert digest() == before


def test_bundled_protocol_resolves_from_built_wheel(tmp_path):
    """Build the wheel, unpack it, import measure from it: the protocol resolves by name from
    measure/_protocols (no checkout beside it)."""
    import subprocess
    import sys
    import zipfile

    import hatchling.builders.wheel as wheel_builder  # a test extra: missing is a failure
    repo = Path(__file__).resolve().parents[1]
    # the build backend of pyproject.toml, in-process (pip would add seconds of start-up)
    built = list(wheel_builder.WheelBuilder(str(repo)).build(directory=str(tmp_path),
                                                             versions=["standard"]))
    wheel = Path(built[0])
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as zf:
        zf.extractall(site)
    code = ("import measure.session as s; p = s.load_protocol('kumler-bauer-2000'); "
            "print(p.source); print(s.__file__)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"}, timeout=120,
                         cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    source, module = res.stdout.split()
    assert Path(module).is_relative_to(site)
    assert Path(source) == site / "measure" / "_protocols" / "kumler-bauer-2000.toml"
