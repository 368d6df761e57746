"""Camera to deflection field: extraction against the synthetic camera's ground truth.

Every video here is rendered from a simulated string (``piml_casadi.sim``) by the synthetic camera, so
the true centreline is known exactly: the renderer draws the natural cubic spline through the field's
positions (``field_profile``), and the extraction is scored against that spline at its own positions.
Errors are in pixels, over the interior positions (the two end positions lie on the chord by
construction and would flatter the score).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from piml_casadi import ConfigError, DataError, DeflectionField, RecordingError
from piml_casadi.cli import main
from piml_casadi.sim import StringConfig, simulate_string
from piml_casadi.vision import (
    DEFAULT_RED,
    Chord,
    ColourRange,
    ExtractConfig,
    RenderConfig,
    VideoWriter,
    extract_frames,
    extract_video,
    field_profile,
    render_frames,
    render_video,
    scene_geometry,
    smooth_field,
)
from piml_casadi.vision._centreline import extent_within, fit_samples
from piml_casadi.vision._ends import axis_at_end
from piml_casadi.vision._coil import coil_scale

LENGTH = 0.4191


@pytest.fixture(scope="module")
def field() -> DeflectionField:
    """46 noise-free frames (0.2 s at 226 fps) of the plucked nonlinear string, 20 positions."""
    return simulate_string(StringConfig(n_points=20, fps=226.0, duration=0.2, seed=0)).clean


def _errors_px(result, fld: DeflectionField, px_per_m: float) -> np.ndarray:
    truth = field_profile(fld, result.field.z)
    err = (result.field.s - truth) * px_per_m
    m = result.field.mask.copy()
    m[:, [0, -1]] = False
    assert m.sum() > 0.5 * m[:, 1:-1].size, "too few valid entries to score"
    return err[m]


def _rms_px(result, fld: DeflectionField, px_per_m: float) -> float:
    return float(np.sqrt(np.mean(_errors_px(result, fld, px_per_m) ** 2)))


@pytest.fixture(scope="module")
def noisy_video(tmp_path_factory, field):
    """640 x 360, sensor noise sigma 8, mp4v compression."""
    path = tmp_path_factory.mktemp("vid") / "noisy.mp4"
    res = render_video(field, path, RenderConfig(width=640, height=360, noise_sigma=8.0, seed=3))
    return path, res


# --------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("size", [(320, 180), (640, 360)])
def test_clean_frames_subpixel(field, size):
    cfg = RenderConfig(width=size[0], height=size[1])
    geo = scene_geometry(field, cfg)
    frames = list(render_frames(field, cfg))
    res = extract_frames(frames, ExtractConfig(length_m=LENGTH), fps=226.0)
    # Issue target: at most 0.3 px RMS on clean frames (measured about 0.06-0.10 px).
    assert _rms_px(res, field, geo.px_per_m) <= 0.3
    # Worst entry: measured 0.3 px; rounding the per-column centroids to whole pixels makes it about
    # 1 px (and doubles the RMS), so this bound is what shows the measurement is sub-pixel.
    assert np.max(np.abs(_errors_px(res, field, geo.px_per_m))) <= 0.6
    assert res.masked_fraction == 0.0
    # The ends are found to well under a pixel (they set the chord the deflection is measured from).
    np.testing.assert_allclose(res.ends_px, geo.ends_px, atol=0.5)
    assert res.px_per_m == pytest.approx(geo.px_per_m, rel=2e-3)


def test_clean_video_with_compression(tmp_path, field):
    path = tmp_path / "clean.mp4"
    rr = render_video(field, path, RenderConfig(width=640, height=360))
    res = extract_video(path, ExtractConfig(length_m=LENGTH))
    # Issue target 0.3 px on clean frames; the codec's loss is included here (measured about 0.13 px).
    assert _rms_px(res, field, rr.geometry.px_per_m) <= 0.3
    assert res.fps == pytest.approx(226.0)
    assert res.field.n_frames == field.n_frames


def test_noise_and_compression_within_one_pixel(noisy_video, field):
    path, rr = noisy_video
    res = extract_video(path, ExtractConfig(length_m=LENGTH))
    # Issue target: at most 1 px RMS with noise sigma 8 and compression (measured about 0.12 px).
    assert _rms_px(res, field, rr.geometry.px_per_m) <= 1.0
    assert res.masked_fraction < 0.02


@pytest.mark.parametrize("tilt", [6.0, -25.0])
def test_tilted_chord(field, tilt):
    cfg = RenderConfig(width=640, height=480, tilt_deg=tilt, span_fraction=0.7)
    geo = scene_geometry(field, cfg)
    res = extract_frames(list(render_frames(field, cfg)), ExtractConfig(length_m=LENGTH), fps=226.0)
    # Deflection is perpendicular to the chord whatever its angle: same 0.3 px target.
    assert _rms_px(res, field, geo.px_per_m) <= 0.3
    np.testing.assert_allclose(res.ends_px, geo.ends_px, atol=0.5)


def test_vertical_chord(field):
    """Frames turned a quarter clockwise: the chord is vertical and image rows are scanned instead."""
    cfg = RenderConfig(width=480, height=270)
    geo = scene_geometry(field, cfg)
    frames = [cv2.rotate(f, cv2.ROTATE_90_CLOCKWISE) for f in render_frames(field, cfg)]
    res = extract_frames(frames, ExtractConfig(length_m=LENGTH), fps=226.0)
    # Rotating (x, y) -> (H - 1 - y, x): the left end goes to the top (end 1) and "up" goes to the
    # right, which is the positive side of a top-to-bottom chord, so the deflection is unchanged.
    h = cfg.height
    ends = np.stack([h - 1 - geo.ends_px[:, 1], geo.ends_px[:, 0]], axis=1)
    np.testing.assert_allclose(res.ends_px, ends, atol=0.5)
    assert _rms_px(res, field, geo.px_per_m) <= 0.3


def test_given_ends_and_pixel_scale(field):
    cfg = RenderConfig(width=640, height=360)
    geo = scene_geometry(field, cfg)
    frames = list(render_frames(field, cfg))
    ends = tuple(geo.ends_px.ravel())
    res = extract_frames(frames, ExtractConfig(px_per_m=geo.px_per_m, ends=ends), fps=226.0)
    np.testing.assert_allclose(res.ends_px, geo.ends_px, atol=1e-12)
    assert res.field.length == pytest.approx(LENGTH, rel=1e-9)
    assert _rms_px(res, field, geo.px_per_m) <= 0.3
    # Ends given in the other order give the same field (end 1 is the left one).
    rev = extract_frames(frames, ExtractConfig(px_per_m=geo.px_per_m, ends=ends[2:] + ends[:2]), fps=226.0)
    np.testing.assert_array_equal(rev.field.s, res.field.s)


def test_roi_gives_the_same_curve(field):
    cfg = RenderConfig(width=640, height=360)
    geo = scene_geometry(field, cfg)
    frames = list(render_frames(field, cfg))
    full = extract_frames(frames, ExtractConfig(length_m=LENGTH), fps=226.0)
    roi = extract_frames(frames, ExtractConfig(length_m=LENGTH, roi=(40, 60, 560, 260)), fps=226.0)
    assert _rms_px(roi, field, geo.px_per_m) <= 0.3
    np.testing.assert_allclose(roi.ends_px, full.ends_px, atol=0.3)
    np.testing.assert_allclose(roi.field.s * geo.px_per_m, full.field.s * geo.px_per_m, atol=0.3)


def test_positive_up_and_metres(field):
    """The plucked string starts pulled down (negative amplitude): the extraction must say so, in metres."""
    cfg = RenderConfig(width=640, height=360)
    res = extract_frames(list(render_frames(field.select_frames(0, 3), cfg)), ExtractConfig(length_m=LENGTH), fps=226.0)
    s0 = res.field.s[0]
    assert np.nanmin(s0) == pytest.approx(field.s[0].min(), abs=1e-3)  # 1 mm = 1.1 px at this scale
    assert res.field.z[0] == 0.0 and res.field.z[-1] == pytest.approx(LENGTH)
    assert res.field.meta["units"] == {"t": "s", "z": "m", "s": "m"}


def test_inputs_not_modified(field):
    frames = list(render_frames(field.select_frames(0, 5), RenderConfig(width=320, height=180)))
    copies = [f.copy() for f in frames]
    extract_frames(frames, ExtractConfig(length_m=LENGTH), fps=226.0)
    for a, b in zip(frames, copies):
        np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------- occlusion


def test_occluded_positions_are_masked(tmp_path, field):
    path = tmp_path / "occ.mp4"
    cfg = RenderConfig(width=640, height=360, noise_sigma=4.0, occlude=(10, 22), occluder_span=(0.35, 0.6))
    rr = render_video(field, path, cfg)
    res = extract_video(path, ExtractConfig(length_m=LENGTH))
    occ = rr.occluded  # at the field's positions, which are the extraction's (20, ends included)
    np.testing.assert_allclose(res.field.z, field.z, atol=0.5 / rr.geometry.px_per_m)
    # Every occluded entry comes back masked, never guessed.
    assert not (res.field.mask & occ).any()
    # Away from the occluder (more than one diameter from its edges) everything is measured.
    z = res.field.z * rr.geometry.px_per_m
    chord = rr.geometry.chord_px
    far = (z < 0.35 * chord - rr.geometry.diameter_px) | (z > 0.6 * chord + rr.geometry.diameter_px)
    assert res.field.mask[:, far].all()
    assert res.field.mask[:10].all() and res.field.mask[22:].all()
    # And what is measured is as accurate as without the occluder.
    assert _rms_px(res, field, rr.geometry.px_per_m) <= 0.5


def test_whole_frames_occluded_are_masked(field):
    cfg = RenderConfig(width=320, height=180, occlude=(15, 25), occluder_span=(0.0, 1.0))
    geo = scene_geometry(field, cfg)
    res = extract_frames(list(render_frames(field, cfg)), ExtractConfig(length_m=LENGTH), fps=226.0)
    assert not res.field.mask[15:25].any()
    # The track is acquired again when the spring reappears.
    assert res.field.mask[27:].all() and res.field.mask[:15].all()
    assert _rms_px(res, field, geo.px_per_m) <= 0.3


def test_spring_hidden_in_the_first_frames(field):
    """The ends are found in the first good frames; the frames before them come back masked."""
    cfg = RenderConfig(width=320, height=180, occlude=(0, 9), occluder_span=(0.0, 1.0))
    geo = scene_geometry(field, cfg)
    res = extract_frames(list(render_frames(field, cfg)), ExtractConfig(length_m=LENGTH), fps=226.0)
    assert not res.field.mask[:9].any() and res.field.mask[9:].all()
    np.testing.assert_allclose(res.ends_px, geo.ends_px, atol=0.5)
    assert _rms_px(res, field, geo.px_per_m) <= 0.3


@pytest.mark.parametrize("box", [(10, 10, 60, 40), (300, 320, 80, 30), (580, 150, 50, 60), (200, 20, 200, 60)])
def test_compact_red_objects_are_ignored(field, box):
    """A red blob elsewhere in the frame (a cup, a sleeve) is not part of an elongated obstacle."""
    cfg = RenderConfig(width=640, height=360)
    geo = scene_geometry(field, cfg)
    frames = []
    for fr in render_frames(field, cfg):
        x, y, w, h = box
        cv2.rectangle(fr, (x, y), (x + w, y + h), (30, 30, 200), -1)
        frames.append(fr)
    res = extract_frames(frames, ExtractConfig(length_m=LENGTH), fps=226.0)
    np.testing.assert_allclose(res.ends_px, geo.ends_px, atol=0.5)
    assert _rms_px(res, field, geo.px_per_m) <= 0.3 and res.masked_fraction == 0.0


def test_frame_reader_stops_early(noisy_video):
    from piml_casadi.vision import FrameReader

    with FrameReader(noisy_video[0], queue_size=2) as reader:
        for i, frame in enumerate(reader):
            assert frame.shape == (360, 640, 3)
            if i == 3:
                break
    assert not reader._thread.is_alive()


# --------------------------------------------------------------------------- errors write nothing


def _gray_video(path: Path, n: int) -> None:
    with VideoWriter(path, fps=30.0, size=(160, 96)) as w:
        for i in range(n):
            w.write(np.full((96, 160, 3), 120 + i % 3, np.uint8))


@pytest.mark.parametrize(
    "case, args, code, match",
    [
        ("missing", ["extract", "{dir}/nope.mp4", "--length-m", "0.4"], 1, "does not exist"),
        ("unreadable", ["extract", "{dir}/junk.mp4", "--length-m", "0.4"], 1, "Cannot read video"),
        ("empty", ["extract", "{dir}/empty.mp4", "--length-m", "0.4"], 1, "(no frames|Cannot read video)"),
        ("no colour", ["extract", "{dir}/gray.mp4", "--length-m", "0.4"], 1, "No obstacle of the colour"),
        ("no colour, ends", ["extract", "{dir}/gray.mp4", "--length-m", "0.4", "--ends", "10,50,150,50"], 1,
         "No frame .* shows a band"),
        ("roi outside", ["extract", "{dir}/noisy.mp4", "--length-m", "0.4", "--roi", "600,0,100,100"], 1, "outside"),
        ("no scale", ["extract", "{dir}/noisy.mp4"], 1, "Give the scale"),
        ("both scales", ["extract", "{dir}/noisy.mp4", "--length-m", "0.4", "--px-per-m", "1000"], 2, ""),
        ("hsv half", ["extract", "{dir}/noisy.mp4", "--length-m", "0.4", "--hsv-lower", "0,100,100"], 1,
         "both `--hsv-lower` and `--hsv-upper`"),
        ("hsv range", ["extract", "{dir}/noisy.mp4", "--length-m", "0.4", "--hsv-lower", "0,100,100",
                       "--hsv-upper", "200,255,255"], 1, "out of range"),
        ("ends close", ["extract", "{dir}/noisy.mp4", "--length-m", "0.4", "--ends", "10,10,12,10"], 1,
         "less than 8 pixels"),
        ("ends outside", ["extract", "{dir}/noisy.mp4", "--length-m", "0.4", "--ends=-50,10,300,10"], 1,
         "outside the frame"),
        ("points", ["extract", "{dir}/noisy.mp4", "--length-m", "0.4", "--points", "2"], 1, "`--points`"),
        ("negative length", ["extract", "{dir}/noisy.mp4", "--length-m", "-1"], 1, "`--length-m`"),
        ("preview suffix", ["extract", "{dir}/noisy.mp4", "--length-m", "0.4", "--preview", "{dir}/p.gif"], 1,
         "mp4"),
    ],
)
def test_bad_input_clear_error_writes_nothing(tmp_path, noisy_video, capsys, case, args, code, match):
    import shutil

    shutil.copy(noisy_video[0], tmp_path / "noisy.mp4")
    (tmp_path / "junk.mp4").write_bytes(b"this is not a video at all\n" * 10)
    _gray_video(tmp_path / "gray.mp4", 8)
    _gray_video(tmp_path / "empty.mp4", 0)
    before = set(tmp_path.iterdir())
    argv = [a.format(dir=tmp_path) for a in args] + ["-o", str(tmp_path / "out.npz"), "--no-progress"]
    if code == 2:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
    else:
        assert main(argv) == code
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.startswith("piml-casadi extract: error:")
        import re

        assert re.search(match, err), err
    assert set(tmp_path.iterdir()) == before, f"{case}: something was written"


def test_api_errors():
    with pytest.raises(ConfigError, match="exactly one"):
        ExtractConfig()
    with pytest.raises(ConfigError, match="exactly one"):
        ExtractConfig(length_m=1.0, px_per_m=10.0)
    with pytest.raises(ConfigError, match="roi"):
        ExtractConfig(length_m=1.0, roi=(0, 0, 4, 100))
    with pytest.raises(RecordingError, match="no frames"):
        extract_frames([], ExtractConfig(length_m=1.0), fps=30.0)
    with pytest.raises(DataError, match="No obstacle"):
        extract_frames([np.full((90, 160, 3), 128, np.uint8)] * 3, ExtractConfig(length_m=1.0), fps=30.0)
    with pytest.raises(ConfigError, match="mp4"):
        RenderConfig()  # valid
        render_video(simulate_string(StringConfig(n_points=5, duration=0.02)).clean, "x.gif")


# --------------------------------------------------------------------------- determinism, CLI


def test_extraction_and_rendering_are_deterministic(tmp_path, noisy_video, field):
    path, _ = noisy_video
    a = extract_video(path, ExtractConfig(length_m=LENGTH, smooth=True))
    b = extract_video(path, ExtractConfig(length_m=LENGTH, smooth=True))
    np.testing.assert_array_equal(a.field.s, b.field.s)
    np.testing.assert_array_equal(a.field.mask, b.field.mask)
    np.testing.assert_array_equal(a.ends_px, b.ends_px)
    cfg = RenderConfig(width=320, height=180, noise_sigma=8.0, seed=5)
    short = field.select_frames(0, 8)
    p1, p2 = tmp_path / "a.mp4", tmp_path / "b.mp4"
    render_video(short, p1, cfg)
    render_video(short, p2, cfg)
    assert p1.read_bytes() == p2.read_bytes()


def test_cli_render_extract_json_and_preview(tmp_path, field, capsys):
    fpath = tmp_path / "f.npz"
    field.save(fpath)
    vid, out, prev = tmp_path / "v.avi", tmp_path / "e.npz", tmp_path / "prev.mp4"
    assert main(["render", str(fpath), "-o", str(vid), "--width", "320", "--height", "180", "--noise", "8",
                 "--occlude", "5:9", "--seed", "1", "--json", "--no-progress"]) == 0
    rj = json.loads(capsys.readouterr().out)
    assert rj["frames"] == field.n_frames and rj["width"] == 320
    assert main(["extract", str(vid), "-o", str(out), "--length-m", str(LENGTH), "--points", "15",
                 "--preview", str(prev), "--smooth", "--json", "--no-progress"]) == 0
    ej = json.loads(capsys.readouterr().out)
    assert {"frames", "points", "fps", "masked_fraction", "px_per_m", "processing_fps"} <= set(ej)
    assert ej["frames"] == field.n_frames and ej["points"] == 15 and ej["fps"] == pytest.approx(226.0)
    assert 0.0 < ej["masked_fraction"] < 0.2 and ej["processing_fps"] > 0
    assert ej["px_per_m"] == pytest.approx(rj["px_per_m"], rel=2e-3)
    got = DeflectionField.load(out)
    assert got.n_points == 15 and got.fps == pytest.approx(226.0)
    assert "smoothing" in got.meta["provenance"]
    cap = cv2.VideoCapture(str(prev))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == field.n_frames
    # Plain-text output names the output file.
    assert main(["extract", str(vid), "-o", str(out), "--length-m", str(LENGTH), "--no-progress"]) == 0
    assert str(out) in capsys.readouterr().out


def test_help_lists_commands(capsys):
    for cmd in ("extract", "render"):
        with pytest.raises(SystemExit) as exc:
            main([cmd, "--help"])
        assert exc.value.code == 0
        assert "--json" in capsys.readouterr().out


# --------------------------------------------------------------------------- building blocks


def test_colour_range_wraps_through_zero():
    def hsv_pixel(h, s, v):
        return cv2.cvtColor(np.array([[[h, s, v]]], np.uint8), cv2.COLOR_HSV2BGR)

    red = DEFAULT_RED
    for h in (0, 3, 175, 179):
        assert red.score(hsv_pixel(h, 230, 200))[0, 0] == 255
    for h in (30, 90, 140):
        assert red.score(hsv_pixel(h, 230, 200))[0, 0] == 0
    assert red.score(hsv_pixel(0, 20, 200))[0, 0] == 0  # grey is not red
    green = ColourRange(lower=(50, 100, 50), upper=(70, 255, 255))
    assert not green.wraps and green.score(hsv_pixel(60, 200, 200))[0, 0] == 255
    assert green.score(hsv_pixel(0, 200, 200))[0, 0] == 0
    with pytest.raises(ConfigError, match="lower S and V"):
        ColourRange(lower=(0, 200, 0), upper=(10, 100, 255))


def test_score_is_monotone_in_saturation():
    """A soft score: partial membership between the bounds, never decreasing towards the range."""
    s = np.arange(0, 256, dtype=np.uint8)
    hsv = np.stack([np.zeros_like(s), s, np.full_like(s, 200)], axis=-1)[None]
    score = DEFAULT_RED.score(cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR))[0].astype(int)
    assert np.all(np.diff(score) >= -2)  # HSV -> BGR -> HSV round trip can move S by a level
    assert score[0] == 0 and score[-1] == 255 and ((score > 0) & (score < 255)).sum() >= 10


@pytest.mark.parametrize("offset", [0.0, 0.1, 0.25, 0.5, 0.8])
def test_scanline_centroid_is_subpixel(offset):
    """An anti-aliased horizontal red band whose centre sits between pixel rows."""
    from piml_casadi.vision._centreline import measure_scanlines

    h, w, centre, half_width = 60, 80, 30.0 + offset, 5.0
    rows = np.arange(h, dtype=float)[:, None]
    cover = np.clip(half_width + 0.5 - np.abs(rows - centre), 0.0, 1.0)  # exact pixel coverage of the band
    red, grey = np.array([40.0, 30.0, 200.0]), np.array([150.0, 155.0, 160.0])
    img = np.rint(cover[..., None] * red + (1 - cover[..., None]) * grey)
    img = np.broadcast_to(img, (h, w, 3)).astype(np.uint8).copy()
    scan = np.arange(10, 70)
    c, mass = measure_scanlines(img, scan, np.full(scan.size, 31.0), 15, DEFAULT_RED, vertical=False)
    # The two edges are alike here, so the centroid of the soft score is unbiased: 0.05 px allows for
    # the 8-bit rounding of the edge pixels' colour.
    np.testing.assert_allclose(c, centre, atol=0.05)
    np.testing.assert_allclose(mass, 2 * half_width, atol=1.0)
    cv, _ = measure_scanlines(img.transpose(1, 0, 2).copy(), scan, np.full(scan.size, 31.0), 15, DEFAULT_RED,
                              vertical=True)
    np.testing.assert_allclose(cv, centre, atol=0.05)


def test_fit_samples_exact_on_quadratics():
    rng = np.random.default_rng(0)
    u = np.arange(0.0, 301.0)
    for _ in range(20):
        a, b, c = rng.normal(size=3) * [5.0, 0.05, 1e-4]
        v = a + b * u + c * u * u
        us = np.linspace(0, 300, 13)
        vs, ok = fit_samples(u, v, np.ones_like(u), np.ones(u.size, bool), us, 15.0)
        assert ok.all()
        # A local quadratic fit reproduces a quadratic exactly (up to rounding).
        np.testing.assert_allclose(vs, a + b * us + c * us * us, atol=1e-7)


def _zigzag(u, ui, side, period, a, b, rng=None):
    """Centroids of an open coil next to an end: a straight axis a + b d plus a sheared zig-zag."""
    d = (u - ui) if side == 0 else (ui - u)
    k = 2.0 * np.pi / period
    return a + b * d + 15.0 * np.cos(k * d + 0.7) + 2.0 * np.sin(2 * k * d) - 0.8 * np.cos(3 * k * d + 0.2)


@pytest.mark.parametrize("side", [0, 1])
def test_axis_at_end_recovers_an_open_coils_axis(side):
    u = np.arange(-10.0, 400.0)
    ui = 3.3 if side == 0 else 390.6
    period, a, b = 32.5, -4.2, 0.6
    v = _zigzag(u, ui, side, period, a, b)
    ok = np.isfinite(v)
    # The model holds exactly (three harmonics, straight axis): the intercept up to rounding.
    fit = {"start": 1.0, "stop": 2.5 * period + 1.0, "period": period}
    assert axis_at_end(u, v, ok, ui, side, **fit) == pytest.approx(a, abs=1e-9)
    # A tenth of the columns, all in the first turn, pulled 6 px aside (a background of another colour
    # under the wire next to the end) and a gap of missing columns: the biweight gives the pulled
    # columns no weight, the gap is not bridged.
    rng = np.random.default_rng(0)
    d = (u - ui) if side == 0 else (ui - u)
    near = np.nonzero((d >= 1) & (d <= 2.5 * period))[0]
    bad = rng.choice(near[d[near] <= period], near.size // 10, replace=False)
    v2 = v.copy()
    v2[bad] += 6.0
    ok2 = ok.copy()
    ok2[near[20:30]] = False
    v2[near[20:30]] = np.nan
    assert axis_at_end(u, v2, ok2, ui, side, **fit) == pytest.approx(a, abs=1e-6)
    # The plain least-squares fit (no reweighting) is pulled: the test can tell the robust fit apart.
    A = np.stack([np.ones(near.size), d[near] / period]
                 + [f(h * 2 * np.pi / period * d[near]) for h in (1, 2, 3) for f in (np.cos, np.sin)], axis=1)
    keep = ok2[near]
    plain = np.linalg.lstsq(A[keep], v2[near][keep], rcond=None)[0][0]
    assert abs(plain - a) > 0.1
    # Too few columns: no answer rather than a guess.
    assert axis_at_end(u, v, np.abs(d) < 10, ui, side, **fit) is None
    # A band (no turn spacing): the straight line alone, to rounding.
    line = a + b * d
    assert axis_at_end(u, line, ok, ui, side, start=2.0, stop=70.0) == pytest.approx(a, abs=1e-9)


@pytest.mark.parametrize("bend", [0.0, 40.0, 120.0])
def test_coil_scale_finds_the_turn_spacing_not_a_multiple(bend):
    # A clean zig-zag peaks about as high at every multiple of its spacing (the old failure: the
    # highest peak, the seventh, was taken for the spacing), on a string bent by up to 120 px.
    u = np.arange(0.0, 960.0)
    period = 32.47
    v = bend * np.sin(np.pi * u / 960.0) + 15.0 * np.cos(2 * np.pi * u / period + 0.3)
    sc = coil_scale(u, v, np.full(u.size, 4.5))
    assert sc.period == pytest.approx(period, rel=2e-3)
    assert sc.band == pytest.approx(4.5)
    # A band (centroids that wander less than its width) has no turn spacing.
    rng = np.random.default_rng(1)
    assert coil_scale(u, bend * np.sin(np.pi * u / 960.0) + 0.3 * rng.standard_normal(u.size),
                      np.full(u.size, 30.0)).period is None


def test_extent_within_has_a_pixel_of_slack():
    extent = np.array([1.7, 1.9, 4.0, 6.3, 6.5])
    # Typical 4 px: [0.7 * 4 - 1, 1.35 * 4 + 1] = [1.8, 6.4].
    np.testing.assert_array_equal(extent_within(extent, 4.0, 0.7, 1.35), [False, True, True, True, False])
    np.testing.assert_array_equal(extent_within(extent, 4.0, 0.7), [False, True, True, True, True])


def test_fit_samples_never_bridges_a_gap():
    u = np.arange(0.0, 201.0)
    v = np.sin(u / 30.0)
    valid = np.ones(u.size, bool)
    valid[90:120] = False
    us = np.linspace(0, 200, 41)
    vs, ok = fit_samples(u, v, np.ones_like(u), valid, us, 12.0)
    inside_gap = (us >= 90) & (us < 120)
    assert not ok[inside_gap].any() and np.isnan(vs[inside_gap]).all()
    assert ok[(us < 80) | (us > 130)].all()


def test_chord_round_trip():
    rng = np.random.default_rng(1)
    ch = Chord(np.array([10.3, 200.7]), np.array([600.1, 150.2]))
    xy = rng.uniform(0, 600, size=(50, 2))
    u, v = ch.to_chord(xy)
    np.testing.assert_allclose(ch.to_image(u, v), xy, atol=1e-9)
    # v is positive up (towards smaller image rows) for a left-to-right chord.
    _, v_up = ch.to_chord(ch.to_image(100.0, 0.0) + np.array([0.0, -5.0]))
    assert v_up > 0


@pytest.mark.parametrize("seed, order", [(0, "auto"), (1, "auto"), (2, "velocity"), (3, "acceleration")])
def test_smoother_estimates_noise_and_reduces_error(seed, order):
    rng = np.random.default_rng(seed)
    fps, T, N = 226.0, 400, 6
    t = np.arange(T) / fps
    z = np.linspace(0, 1, N)
    truth = 0.05 * np.exp(-0.5 * t)[:, None] * np.cos(2 * np.pi * 4.0 * t)[:, None] * np.sin(np.pi * (z + 0.1))[None]
    sigma = 0.002 * (1 + np.arange(N) / N)  # a different noise level at each point
    obs = truth + rng.normal(size=truth.shape) * sigma
    mask = rng.uniform(size=obs.shape) > 0.1
    fld = DeflectionField(t=t, z=z, s=np.where(mask, obs, np.nan), mask=mask, meta={"fps": fps})
    res = smooth_field(fld, order=order)
    assert all(m in ("velocity", "acceleration") for m in res.model)
    # Maximum likelihood recovers each point's noise level: 400 frames give a relative standard error
    # of about 1/sqrt(2 * 360) = 4 %; 15 % leaves room for the smoother's own bias.
    np.testing.assert_allclose(res.measurement_std, sigma, rtol=0.15)
    np.testing.assert_array_equal(res.field.mask, mask)
    raw = np.sqrt(np.mean((obs - truth)[mask] ** 2))
    sm = np.sqrt(np.mean((res.field.s - truth)[mask] ** 2))
    assert sm < 0.6 * raw


def test_smoother_errors():
    fld = DeflectionField(t=np.arange(4) / 10.0, z=[0.0, 1.0], s=np.zeros((4, 2)), meta={"fps": 10.0})
    with pytest.raises(DataError, match="at least 5 frames"):
        smooth_field(fld)
    fld = DeflectionField(t=[0, 1, 2, 3, 5, 6], z=[0.0, 1.0], s=np.zeros((6, 2)))
    with pytest.raises(DataError, match="evenly spaced"):
        smooth_field(fld)
    with pytest.raises(DataError, match="order"):
        smooth_field(fld, order="jerk")
