"""A colour channel's edges seeded by green's fit (edges.trace_edges → find_edges(like=))."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from render_support import noisy_planes

from measure import synth
from measure.mapping import edges as edg
from measure.mapping import geometry

SCENE = synth.Scene(phase_deg=0.7)


@pytest.fixture(scope="module")
def rgb_picture():
    """A rendered 1000×656 tape picture's three linear planes (with the lens's lateral
    colour) and its geometry."""
    cam = dataclasses.replace(synth.D1_CAMERA, width_px=1000, height_px=656,
                              pixel_pitch_mm=2 * synth.D1_CAMERA.pixel_pitch_mm,
                              centre_offset_px=(2.5, -1.5), roll_deg=2.0, capture="dng")
    lens = synth.Lens(f_mm=7.0, alpha=0.46, field_stop_deg=95.0)
    lin = synth.render_linear("mapping", lens, cam, SCENE,
                              channels=("red", "green", "blue"))
    planes = noisy_planes(lin, seed=1)
    geo = geometry.find_geometry(planes["green"], width_px=cam.width_px,
                                 height_px=cam.height_px)
    return planes, geo, cam, lens


def test_trace_edges_is_find_edges(rgb_picture):
    planes, geo, _cam, _lens = rgb_picture
    es, seed = edg.trace_edges(planes["green"], geo, channel="green")
    ref = edg.find_edges(planes["green"], geo, channel="green")
    np.testing.assert_array_equal(es.s_px, ref.s_px)
    np.testing.assert_array_equal(es.sigma_px, ref.sigma_px)
    assert seed.s_det.size == seed.p2.shape[0] >= es.n


def _errors(es, cam, lens, channel):
    """Each edge's error against the nearest analytic edge of its channel (px)."""
    tr = synth.edge_truth(lens, cam, SCENE, channel=channel)
    tr = tr[tr.visible]
    model = synth.camera_model(lens, cam, channel=channel)
    xy = es.xy_px()
    c, s = np.cos(model.roll_rad), np.sin(model.roll_rad)
    s_found = c * (xy[:, 0] - model.centre_x_px) + s * (xy[:, 1] - model.centre_y_px)
    d = s_found[:, None] - tr.s_px.to_numpy()[None, :]
    return d[np.arange(s_found.size), np.argmin(np.abs(d), axis=1)]


@pytest.mark.parametrize("channel", ["red", "blue"])
def test_seeded_colour_edges_are_as_accurate_as_their_own_fit(rgb_picture, channel):
    """Seeded by green, a colour channel finds the same edges as on its own fit, as close
    to its own channel's analytic edges, with σ as honest (the windows differ by the
    colour's shift, so positions differ by a fraction of their σ)."""
    planes, geo, cam, lens = rgb_picture
    _es, seed = edg.trace_edges(planes["green"], geo, channel="green")
    own = edg.find_edges(planes[channel], geo, channel=channel)
    seeded = edg.find_edges(planes[channel], geo, channel=channel, like=seed)
    assert seeded.channel == channel
    assert abs(seeded.n - own.n) <= 2
    e_own, e_seed = _errors(own, cam, lens, channel), _errors(seeded, cam, lens, channel)
    rms_own, rms_seed = np.sqrt(np.mean(e_own ** 2)), np.sqrt(np.mean(e_seed ** 2))
    assert rms_seed <= 1.1 * rms_own + 1e-3
    chi_own = np.sqrt(np.mean((e_own / own.sigma_px) ** 2))
    chi_seed = np.sqrt(np.mean((e_seed / seeded.sigma_px) ** 2))
    assert chi_seed <= 1.1 * chi_own + 0.05
    assert np.median(seeded.sigma_px) == pytest.approx(np.median(own.sigma_px), rel=0.03)
