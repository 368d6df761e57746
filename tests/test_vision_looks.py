"""Extraction of the spring's axis across the synthetic camera's looks.

Each look is a seeded 1280 x 720 render of the same simulated string (30 frames at 226 fps), with sensor
noise sigma 6 and mp4v compression: the closed-pitch coil (the default), an open-pitch coil (a helix of
1.8 mm wire with a pitch of one coil diameter, so gaps show the background between the turns), a chord
tilted by 4 degrees, a cluttered background of non-red objects, and a grey pole crossing the frame in
front of the spring for 12 frames. The truth is the axis (the deflection curve the renderer winds the
coil around) and which of the field's positions the pole hides in which frame.

Targets: the axis to at most 0.5 px RMS over the interior positions (the end positions lie on the chord
by construction), at most 2 % of the visible positions masked, at least 95 % of the hidden ones.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from piml_casadi import ConfigError
from piml_casadi.cli import main
from piml_casadi.sim import StringConfig, simulate_string
from piml_casadi.vision import ExtractConfig, RenderConfig, extract_video, field_profile, render_video

LENGTH = 0.4191
N_FRAMES = 30
OPEN = {"pitch_m": 0.0142, "wire_m": 0.0018}
POLE = {"occlude": (9, 21), "occluder": "pole", "occluder_span": (0.15, 0.85)}
LOOKS = {
    "closed": {},
    "closed_tilt_clutter": {"tilt_deg": 4.0, "clutter": True},
    "closed_pole": POLE,
    "open": OPEN,
    "open_tilt_clutter": {**OPEN, "tilt_deg": 4.0, "clutter": True},
    "open_pole": {**OPEN, **POLE},
    "open_tilt_clutter_pole": {**OPEN, "tilt_deg": 4.0, "clutter": True, **POLE},
}


@pytest.fixture(scope="module")
def field():
    return simulate_string(StringConfig(n_points=20, fps=226.0, duration=(N_FRAMES - 1) / 226.0, seed=0)).clean


@pytest.fixture(scope="module")
def extracted(tmp_path_factory, field):
    """Render each look once and extract it (cached per look for the module)."""
    cache: dict[str, tuple] = {}
    folder = tmp_path_factory.mktemp("looks")

    def get(name: str):
        if name not in cache:
            path = folder / f"{name}.mp4"
            rr = render_video(field, path, RenderConfig(width=1280, height=720, noise_sigma=6.0, seed=2, **LOOKS[name]))
            cache[name] = (rr, extract_video(path, ExtractConfig(length_m=LENGTH)))
        return cache[name]

    return get


def _axis_rms(res, rr, field) -> float:
    truth = field_profile(field, res.field.z) * rr.geometry.px_per_m
    err = res.field.s * rr.geometry.px_per_m - truth
    m = res.field.mask.copy()
    m[:, [0, -1]] = False
    assert m.sum() > 0.5 * m[:, 1:-1].size, "too few valid entries to score"
    return float(np.sqrt(np.mean(err[m] ** 2)))


@pytest.mark.parametrize("name", list(LOOKS))
def test_axis_and_masking_on_each_look(extracted, field, name):
    rr, res = extracted(name)
    # The extraction's positions are the field's (20, ends included), so the truth of what is hidden
    # applies to them directly.
    np.testing.assert_allclose(res.field.z, field.z, atol=0.5 / rr.geometry.px_per_m)
    assert _axis_rms(res, rr, field) <= 0.5
    hidden = rr.occluded
    assert 1.0 - res.field.mask[~hidden].mean() <= 0.02
    if hidden.any():
        assert 1.0 - res.field.mask[hidden].mean() >= 0.95


@pytest.mark.parametrize("name", ["closed", "open", "open_tilt_clutter"])
def test_scales_found_from_the_data(extracted, name):
    rr, res = extracted(name)
    geo = rr.geometry
    # The apparent diameter is the coil's (its envelope), not the wire's.
    assert res.diameter_px == pytest.approx(geo.diameter_px, rel=0.05)
    if rr.config.open_pitch:
        # The turn spacing along the chord is the pitch (the turns keep their places along the chord).
        assert res.turn_spacing_px == pytest.approx(rr.config.pitch_m * geo.px_per_m, rel=0.01)
    else:
        assert res.turn_spacing_px is None


@pytest.mark.parametrize(("seed", "look"), [
    (6, {"clutter": True}),  # dark clutter behind the wire at the left end
    (10, {"clutter": True}),  # cyan clutter at the left end: the wire's edges lose their hue there
    (13, {"tilt_deg": 4.0, "clutter": True}),  # the wire is cut at the flat of a turn at both ends
    # A 2.5 mm wire: about as thick as the mask's opening kernel, which breaks it into its turns.
    (1, {"tilt_deg": 4.0, "clutter": True, "wire_m": 0.0025}),
])
def test_open_coil_on_other_backgrounds_and_wires(tmp_path, field, seed, look):
    path = tmp_path / f"seed{seed}.mp4"
    rr = render_video(field, path, RenderConfig(width=1280, height=720, noise_sigma=6.0, seed=seed, **{**OPEN, **look}))
    res = extract_video(path, ExtractConfig(length_m=LENGTH))
    assert _axis_rms(res, rr, field) <= 0.5
    assert 1.0 - res.field.mask.mean() <= 0.02


def test_open_coil_ends(extracted):
    rr, res = extracted("open_tilt_clutter")
    truth = rr.geometry.ends_px
    along = (truth[1] - truth[0]) / np.linalg.norm(truth[1] - truth[0])
    across = np.array([-along[1], along[0]])
    err = np.asarray(res.ends_px) - truth
    # The ends are found on the axis, not on the wire (which is up to a coil radius, 16 px, off it):
    # across the chord within 0.6 px, which leaves room for the offset the whole measured axis shares
    # (the colour score of the wire's shaded edges), which cancels in the deflection.
    assert np.all(np.abs(err @ across) <= 0.6)
    # Along the chord the end is where the red stops; the video stores the colour at half resolution
    # (4:2:0), so the cut is known to about a pixel.
    assert np.all(np.abs(err @ along) <= 1.0)


def test_truth_of_the_looks(extracted, field):
    rr, _ = extracted("open_pole")
    # The axis truth lies on the chord at the fixed ends and follows the field in between.
    geo = rr.geometry
    np.testing.assert_allclose(rr.axis_px[:, 0], np.broadcast_to(geo.ends_px[0], (N_FRAMES, 2)), atol=1e-6)
    # The pole hides some positions only while it is in front, and never all of them.
    a, b = POLE["occlude"]
    assert not rr.occluded[:a].any() and not rr.occluded[b:].any()
    assert rr.occluded[a:b].any(axis=1).all() and not rr.occluded[a:b].all(axis=1).any()


def test_render_is_deterministic(tmp_path, field):
    cfg = RenderConfig(width=320, height=180, noise_sigma=6.0, seed=4, clutter=True, **OPEN, **POLE)
    short = field.select_frames(0, 12)
    a = render_video(short, tmp_path / "a.avi", cfg)
    b = render_video(short, tmp_path / "b.avi", cfg)
    assert (tmp_path / "a.avi").read_bytes() == (tmp_path / "b.avi").read_bytes()
    np.testing.assert_array_equal(a.occluded, b.occluded)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"wire_m": 0.006}, "exceeds `pitch_m`"),
        ({"pitch_m": 0.02, "wire_m": 0.008}, "less than half of `diameter_m`"),
        ({"occluder": "arm"}, "`occluder` must be"),
        ({"pole_m": 0.0}, "pole_m"),
        ({"clutter": "yes"}, "`clutter` must be"),
    ],
)
def test_render_config_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        RenderConfig(**kwargs)


def test_cli_render_looks_and_truth(tmp_path, field, capsys):
    src = tmp_path / "f.npz"
    field.select_frames(0, 8).save(src)
    out = tmp_path / "v.avi"
    code = main(["render", str(src), "-o", str(out), "--width", "320", "--height", "180", "--pitch", "0.0142",
                 "--wire", "0.0018", "--clutter", "--occlude", "2:6", "--occluder", "pole", "--json", "--no-progress"])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert data["open_pitch"] is True and data["clutter"] is True and data["occluder"] == "pole"
    assert np.asarray(data["axis_px"]).shape == (8, field.n_points, 2)
    assert np.asarray(data["occluded"]).shape == (8, field.n_points)
    code = main(["render", str(src), "-o", str(tmp_path / "w.avi"), "--wire", "0.01", "--no-progress"])
    assert code != 0
    assert "`--wire`" in capsys.readouterr().err


def test_cli_extract_reports_the_turn_spacing(tmp_path, extracted, capsys):
    rr, res = extracted("open")
    code = main(["extract", str(rr.path), "-o", str(tmp_path / "f.npz"), "--length-m", str(LENGTH), "--json",
                 "--no-progress"])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert data["turn_spacing_px"] == pytest.approx(res.turn_spacing_px)
    assert data["diameter_px"] == pytest.approx(res.diameter_px)
