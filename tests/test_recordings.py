"""Import of tracked-points recordings: synthetic recordings with a known answer, then the shared ones."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import scipy.io
from numpy.testing import assert_allclose, assert_array_equal

from piml_casadi import ConfigError, RecordingError, import_points, read_points

# Synthetic geometry: ends in pixels (a tilted chord), a half-sine of amplitude AMP_PX (positive = up).
A_PX = np.array([20.0, 600.0])
B_PX = np.array([1900.0, 640.0])
CHORD_PX = float(np.hypot(*(B_PX - A_PX)))
E = (B_PX - A_PX) / CHORD_PX
UP = np.array([E[1], -E[0]])  # up in the image: towards smaller rows
LENGTH_M = 0.4191
PX_PER_M = CHORD_PX / LENGTH_M


def frame_points(amp_px: float, n: int = 100, u: np.ndarray | None = None) -> np.ndarray:
    """Points (x, y) of a half-sine of amplitude ``amp_px`` over the chord, sorted by x."""
    if u is None:
        u = np.linspace(0.0, CHORD_PX, n)
    v = amp_px * np.sin(np.pi * u / CHORD_PX)
    p = A_PX + np.outer(u, E) + np.outer(v, UP)
    return p[np.argsort(p[:, 0], kind="stable")]


def write_rec(path, frames: list[np.ndarray], *, dtype=float) -> None:
    x = np.concatenate([p[:, 0] for p in frames])
    y = np.concatenate([p[:, 1] for p in frames])
    z = np.concatenate([np.full(len(p), k) for k, p in enumerate(frames)])
    scipy.io.savemat(path, {"x": x[None].astype(dtype), "y": y[None].astype(dtype), "z": z[None].astype(np.int32)})


def amps(T: int) -> np.ndarray:
    return 300.0 * np.cos(2 * np.pi * np.arange(T) / 20.0)


@pytest.fixture
def synthetic(tmp_path):
    path = tmp_path / "synthetic.mat"
    write_rec(path, [frame_points(a) for a in amps(30)])
    return path


# ---------------------------------------------------------------------- synthetic: known answer


def test_synthetic_half_sine_is_recovered(synthetic):
    f = import_points(synthetic, n_points=20, fps=100.0, length_m=LENGTH_M, ends="recording")
    assert (f.n_frames, f.n_points) == (30, 20)
    assert_allclose(f.z, np.linspace(0, LENGTH_M, 20))
    assert_allclose(f.t, np.arange(30) / 100.0)
    truth = np.outer(amps(30), np.sin(np.pi * f.z / LENGTH_M)) / PX_PER_M
    # PCHIP through 100 samples of a 300 px half-sine (spacing h = 19 px) errs ~ h^3 |v'''| ~ 1e-3 px in smooth
    # parts (measured max 0.002 px); 0.05 px (1e-5 m) leaves room for the monotone limiter near the crest
    # and is still 6000 times below the amplitude.
    assert_allclose(f.s, truth, atol=0.05 / PX_PER_M)
    assert f.mask.all()
    assert_array_equal(f.s[:, [0, -1]], 0.0)
    prov = f.meta["provenance"]
    assert_allclose(prov["ends_px"], [A_PX, B_PX])
    assert prov["px_per_m"] == pytest.approx(PX_PER_M, rel=1e-12)
    assert prov["frames"] == list(range(30)) and prov["file"] == "synthetic.mat"
    assert prov["sha256"] == hashlib.sha256(synthetic.read_bytes()).hexdigest()
    assert f.meta["fps"] == 100.0 and f.meta["source"] == "recording:synthetic.mat"


def test_up_is_positive(synthetic):
    f = import_points(synthetic, ends="recording")
    mid = f.n_points // 2
    # Frame 0 has amp = +300 px along UP, i.e. towards smaller image rows: positive deflection.
    p = read_points(synthetic).points[0]
    assert p[np.argmax(np.abs(p[:, 1] - 620)), 1] < 600  # the crest is above the ends in the image
    assert f.s[0, mid] > 0 and f.s[10, mid] < 0  # frame 10: amp = -300 px, pulled down


def test_length_sets_the_scale(synthetic):
    f1 = import_points(synthetic, length_m=0.4, ends="recording")
    f2 = import_points(synthetic, length_m=0.8, ends="recording")
    assert_allclose(f2.s, 2 * f1.s, rtol=1e-12, atol=1e-15)
    assert f2.meta["provenance"]["px_per_m"] == pytest.approx(CHORD_PX / 0.8)


def test_duplicates_and_order_do_not_matter(tmp_path, synthetic):
    clean = import_points(synthetic, ends="recording")
    rng = np.random.default_rng(0)
    frames = []
    for a in amps(30):
        p = frame_points(a)
        dup = p[rng.integers(0, len(p), 40)]  # duplicated tracked points, as in the real data
        q = np.vstack([p, dup])
        frames.append(q[np.argsort(q[:, 0], kind="stable")])
    path = tmp_path / "dup.mat"
    write_rec(path, frames)
    assert_allclose(import_points(path, ends="recording").s, clean.s, atol=1e-12)


def test_shared_chord_coordinate_is_averaged(tmp_path):
    """Points on one vertical line (same x, several rows) on a horizontal chord: their mean is used."""
    u = np.linspace(0, 1000, 51)
    frames = []
    for _ in range(3):
        p = np.column_stack([u, 500.0 - 50 * np.sin(np.pi * u / 1000)])
        extra = np.array([[500.0, 440.0], [500.0, 460.0]])  # mean 450 = the curve's own value at x = 500
        q = np.vstack([p, extra])
        frames.append(q[np.argsort(q[:, 0], kind="stable")])
    path = tmp_path / "vertical.mat"
    write_rec(path, frames)
    f = import_points(path, n_points=3, length_m=1.0, ends="recording")
    assert_allclose(f.s[:, 1], 50 / 1000, rtol=1e-12)  # 50 px up on a 1000 px chord of 1 m


def test_too_few_points_masks_the_frame(tmp_path):
    frames = [frame_points(a) for a in amps(6)]
    frames[2] = np.repeat(frames[2][[0, 50, 99]], 30, axis=0)  # 90 entries, 3 distinct points
    frames[4] = frames[4][:0]  # no entry at all for frame 4 (z skips it)
    path = tmp_path / "sparse.mat"
    write_rec(path, frames)
    rec = read_points(path)
    assert rec.n_frames == 6 and rec.points[4].shape == (0, 2)
    f = import_points(path, ends="recording")
    assert_array_equal(f.mask.all(axis=1), [True, True, False, True, False, True])
    assert not f.mask[2].any() and not f.mask[4].any()
    assert np.isnan(f.s[2]).all()
    f2 = import_points(path, min_points=3, ends="recording")  # 3 distinct points are now enough, but 50% gaps are not bridged
    assert_array_equal(f2.mask[2], np.arange(20) % 19 == 0)
    assert import_points(path, min_points=3, max_gap=1.0, ends="recording").mask[2].all()


def test_unobserved_positions_are_masked_not_invented(tmp_path):
    frames = [frame_points(a) for a in amps(4)]
    u = np.linspace(0, CHORD_PX, 100)
    kept = u[(u < 0.3 * CHORD_PX) | (u > 0.7 * CHORD_PX)]  # a gap of 40% of the length
    frames[1] = frame_points(amps(4)[1], u=kept)
    left = u[u < 0.6 * CHORD_PX]  # the right part is missing
    frames[3] = frame_points(amps(4)[3], u=left)
    path = tmp_path / "gaps.mat"
    write_rec(path, frames)
    f = import_points(path, n_points=21, ends="recording")
    zf = f.z / LENGTH_M
    inner = np.arange(21)[1:-1]
    lo, hi = kept[kept < 0.5 * CHORD_PX].max() / CHORD_PX, kept[kept > 0.5 * CHORD_PX].min() / CHORD_PX
    gap = (zf > lo) & (zf < hi)  # strictly between the last point before the gap and the first after it
    assert gap.sum() == 9
    assert_array_equal(f.mask[1, inner], ~gap[inner])
    assert_array_equal(f.mask[3, inner], zf[inner] <= left.max() / CHORD_PX)  # z/L = 0.6 is just beyond
    # The fixed ends stay 0 (the boundary condition), measured or not.
    assert_array_equal(f.s[[1, 3]][:, [0, -1]], 0.0)
    assert f.mask[[0, 2]].all()
    g = import_points(path, n_points=21, max_gap=0.5, ends="recording")  # a 40% gap is now bridged
    assert g.mask[1].all()


def test_non_finite_points_are_dropped(tmp_path, synthetic):
    frames = [frame_points(a) for a in amps(30)]
    frames[5] = frames[5].copy()
    frames[5][10:20, 1] = np.nan
    path = tmp_path / "nan.mat"
    write_rec(path, frames)
    f = import_points(path, ends="recording")
    assert f.mask.all()
    assert_allclose(f.s[5], import_points(synthetic, ends="recording").s[5], atol=0.2 / PX_PER_M)  # 10 of 100 points missing


def test_frame_window_uses_the_recording_numbering(synthetic):
    full = import_points(synthetic, ends="recording")
    w = import_points(synthetic, frames=(7, 19), ends="recording")
    assert w.n_frames == 12
    assert w.meta["provenance"]["frames"] == list(range(7, 19))
    assert_array_equal(w.frame_numbers, np.arange(7, 19))
    assert_allclose(w.t, np.arange(7, 19) / 226.0)
    assert_array_equal(w.s, full.s[7:19])  # ends from the whole recording: a window is a slice
    assert import_points(synthetic, frames=(None, 5), ends="recording").n_frames == 5
    assert import_points(synthetic, frames=(25, None), ends="recording").n_frames == 5


def test_ends_per_frame_follow_moving_ends(tmp_path):
    frames = []
    for k, a in enumerate(amps(5)):
        p = frame_points(a)
        frames.append(p + np.array([0.0, 10.0 * k]))  # the whole picture drifts down 10 px per frame
    path = tmp_path / "drift.mat"
    write_rec(path, frames)
    rec_ends = import_points(path, ends="recording")
    own_ends = import_points(path, ends="frame")
    truth = np.outer(amps(5), np.sin(np.pi * own_ends.z / LENGTH_M)) / PX_PER_M
    assert_allclose(own_ends.s, truth, atol=0.05 / PX_PER_M)
    assert own_ends.meta["provenance"]["ends_px"] is None
    # With one pair of ends for the recording, the drift shows as deflection (offset ~ 10 px * (k - 2)).
    assert abs(rec_ends.s[0, 10] - truth[0, 10]) * PX_PER_M > 15


def test_mask_repeated_frames(tmp_path):
    frames = [frame_points(a) for a in amps(6)]
    frames[3] = frames[2].copy()
    frames[4] = frames[2].copy()
    path = tmp_path / "rep.mat"
    write_rec(path, frames)
    assert_array_equal(read_points(path).repeated_frames(), [3, 4])
    kept = import_points(path, ends="recording")
    assert kept.mask.all() and kept.meta["provenance"]["repeated_frames"] == [3, 4]
    masked = import_points(path, mask_repeated=True, ends="recording")
    assert_array_equal(masked.mask.any(axis=1), [True, True, True, False, False, True])
    assert import_points(path, frames=(4, 6), ends="recording").meta["provenance"]["repeated_frames"] == [4]


def test_input_file_not_modified(synthetic):
    before = synthetic.read_bytes()
    import_points(synthetic)
    assert synthetic.read_bytes() == before


# ---------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_points": 2}, "`n_points` must be an integer >= 3"),
        ({"n_points": 0}, "`n_points` must be an integer >= 3"),
        ({"n_points": 20.0}, "`n_points` must be an integer >= 3"),
        ({"fps": 0.0}, "`fps` must be a positive"),
        ({"fps": float("nan")}, "`fps` must be a positive"),
        ({"length_m": -0.4}, "`length_m` must be a positive"),
        ({"min_points": 1}, "`min_points` must be >= 2"),
        ({"max_gap": 0.0}, "`max_gap` must be"),
        ({"ends": "left"}, "`ends` must be"),
        ({"frames": (0, 31)}, r"outside the recording, which has frames 0\.\.29"),
        ({"frames": (30, None)}, "outside the recording"),
        ({"frames": (-1, 5)}, "outside the recording"),
        ({"frames": (5, 5)}, "outside the recording"),
        ({"frames": (1.5, 5)}, "must hold integers"),
        ({"frames": 5}, "must be a pair"),
    ],
)
def test_bad_options(synthetic, kwargs, match):
    with pytest.raises(ConfigError, match=match):
        import_points(synthetic, **kwargs)


def _mat(path, **arrays):
    scipy.io.savemat(path, arrays)
    return path


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda p: p, "does not exist"),
        (lambda p: (p.write_text("x,y,z\n1,2,0\n"), p)[1], "not a readable MATLAB"),
        (lambda p: (p.write_bytes(b""), p)[1], "not a readable MATLAB"),
        (lambda p: _mat(p, a=np.zeros(3)), r"missing array\(s\) \['x', 'y', 'z'\] \(found \['a'\]\)"),
        (lambda p: _mat(p, x=np.zeros(3), y=np.zeros(3)), r"missing array\(s\) \['z'\]"),
        (lambda p: _mat(p, x=np.zeros(4), y=np.zeros(3), z=np.zeros(3)), "must have equal length"),
        (lambda p: _mat(p, x=np.zeros((1, 0)), y=np.zeros((1, 0)), z=np.zeros((1, 0))), "empty"),
        (lambda p: _mat(p, x=np.zeros(3), y=np.zeros(3), z=np.array([0, 0.5, 1])), "non-negative integer"),
        (lambda p: _mat(p, x=np.zeros(3), y=np.zeros(3), z=np.array([0, -1, 1])), "non-negative integer"),
        (lambda p: _mat(p, x=np.zeros(3), y=np.zeros(3), z=np.array([0, np.nan, 1])), "non-negative integer"),
        (lambda p: _mat(p, x=np.array(["abc"]), y=np.zeros(1), z=np.zeros(1)), "must be real numbers"),
        (lambda p: _mat(p, x=np.zeros(3) + 1j, y=np.zeros(3), z=np.zeros(3)), "must be real numbers"),
    ],
    ids=["missing", "text", "empty-file", "no-xyz", "no-z", "unequal", "no-points", "frac-z", "neg-z", "nan-z",
         "strings", "complex"],
)
def test_bad_recordings(tmp_path, make, match):
    path = make(tmp_path / "rec.mat")
    with pytest.raises(RecordingError, match=match):
        import_points(path)


def test_no_frame_with_enough_points(tmp_path):
    path = _mat(tmp_path / "rec.mat", x=np.array([1.0, 2.0]), y=np.zeros(2), z=np.zeros(2))
    with pytest.raises(RecordingError, match="cannot locate the ends"):
        import_points(path)


# ---------------------------------------------------------------------- the shared recordings


@pytest.mark.parametrize(("name", "n_frames"), [("rightdown.mat", 1182), ("leftdown.mat", 1246)])
def test_shared_recordings(shared_data_dir, name, n_frames):
    rec = read_points(shared_data_dir / name)
    assert rec.n_frames == n_frames
    assert {p.shape for p in rec.points} == {(100, 2)}
    f = import_points(shared_data_dir / name, ends="recording")
    assert (f.n_frames, f.n_points) == (n_frames, 20)
    assert f.mask.all()  # every frame has 20 or more distinct points
    assert_array_equal(f.s[:, [0, -1]], 0.0)
    assert_allclose(np.diff(f.t), 1 / 226.0, rtol=1e-9)
    prov = f.meta["provenance"]
    # Over 4000 px/m: the 0.4191 m span covers about 1880 of the 1920 image columns.
    assert 4400 < prov["px_per_m"] < 4600
    # About 40% of the frames repeat the previous one exactly (the tracker did not update them).
    assert 0.35 < len(prov["repeated_frames"]) / n_frames < 0.5


@pytest.mark.parametrize(("name", "sign"), [("rightdown.mat", -1), ("leftdown.mat", +1)])
def test_paper_window(shared_data_dir, name, sign):
    path = shared_data_dir / name
    f = import_points(path, frames=(102, 301), n_points=20, ends="recording")
    assert (f.n_frames, f.n_points) == (199, 20)
    assert f.meta["provenance"]["frames"] == list(range(102, 301))
    assert f.mask.all()
    assert f.duration == pytest.approx(198 / 226.0)
    # Independent check of the peak at frame 102: the largest perpendicular distance of the raw tracked
    # points from the chord between the ends. The 20-point resample may only miss the crest between nodes
    # (spacing 22 mm, crest curvature ~ 1/(0.5 m): under 1 mm).
    ends = np.asarray(f.meta["provenance"]["ends_px"])
    e = (ends[1] - ends[0]) / np.hypot(*(ends[1] - ends[0]))
    raw = (read_points(path).usable(102) - ends[0]) @ np.array([e[1], -e[0]]) / f.meta["provenance"]["px_per_m"]
    peak_raw = raw[np.argmax(np.abs(raw))]
    peak = f.s[0, np.argmax(np.abs(f.s[0]))]
    assert np.sign(peak) == np.sign(peak_raw) == sign  # rightdown is down at frame 102, leftdown up
    assert abs(peak - peak_raw) < 1e-3
    # The spring's documented swing is 60 to 80 mm; with the ends at the recording's median extreme points and the
    # 0.4191 m scale the data give 99 mm (rightdown) and 96 mm (leftdown); 85 and 83 mm with each frame's own
    # ends. The test pins the measured range, see the import's documentation for the choice of ends.
    assert 0.09 < abs(peak) < 0.105
    assert np.max(np.abs(f.s)) == pytest.approx(abs(peak))  # the window's peak is at its start


def _reference(shared_data_dir):
    """The paper's window: (time, spatial, defl) as stored, and the (x, y) pixels and frames they came from."""
    t, sp, defl = (
        np.loadtxt(shared_data_dir / f"reference_{k}_rightdown.csv") for k in ("time", "spatial", "defl")
    )
    c, s = np.cos(np.deg2rad(1.0)), np.sin(np.deg2rad(1.0))
    x = (c * sp - s * (0.52 - defl)) * 1919 / 0.97  # 1919 = max(x), 1318 = max(y) over the whole file
    y = (s * sp + c * (0.52 - defl)) * 1318
    frames = np.rint(t * 198).astype(int) + 101
    return t, sp, defl, np.column_stack([x, y]), frames


def test_reference_normalisation_is_understood(shared_data_dir):
    """The paper's processed window is an affine map of the raw tracked pixels (gp_dphs_results.m).

    spatial0 = 0.97 x / max(x), defl0 = y / max(y) over the whole file; the window is the flat indices
    10199, 10204, ..., 29999 (MATLAB 10200:5:30000), i.e. frame 101's last point and then frames 102..299
    at points 4, 9, ..., 99; time is rescaled to [0, 1]; (spatial0, defl0) is rotated by 1 degree and
    defl = 0.52 - rotated defl0 (so up is positive). Inverting the map gives back the raw integer pixels.
    """
    t, _, _, xy, frames = _reference(shared_data_dir)
    assert t.size == 3961
    rec = read_points(shared_data_dir / "rightdown.mat")
    x_max = max(p[:, 0].max() for p in rec.points)
    y_max = max(p[:, 1].max() for p in rec.points)
    assert (x_max, y_max) == (1919, 1318)
    flat = np.arange(10199, 30000, 5)
    assert_array_equal(frames, flat // 100)
    raw = np.array([rec.points[k][i] for k, i in zip(flat // 100, flat % 100)])
    # Float round-off only (the CSVs hold 15 significant digits).
    assert_allclose(xy, raw, atol=1e-8)


def test_import_matches_the_paper_window(shared_data_dir):
    """Our 20-point import of frames 102..299 against the paper's processed samples of the same frames."""
    from scipy.interpolate import CubicSpline

    t, sp, defl, xy, frames = _reference(shared_data_dir)
    f = import_points(shared_data_dir / "rightdown.mat", frames=(102, 300), n_points=20, ends="recording")
    prov = f.meta["provenance"]
    a, b = (np.asarray(v) for v in prov["ends_px"])
    e = (b - a) / np.hypot(*(b - a))
    keep = frames >= 102
    u = ((xy - a) @ e) / prov["px_per_m"]
    ours = np.full(t.size, np.nan)
    for i, k in enumerate(f.frame_numbers):
        sel = frames == k
        ours[sel] = CubicSpline(f.z, f.s[i])(u[sel])
    keep &= (u > 0) & (u < f.length)
    r = np.corrcoef(ours[keep], defl[keep])[0, 1]
    # Measured 0.99923; with each frame's own ends (a chord that tilts with the motion) it is 0.9939.
    assert r > 0.998
    # Their deflection is y / 1318 (rotated by 1 degree), ours perpendicular distance / px_per_m, so after an
    # affine fit (offset, slope, tilt term) the slope is px_per_m / 1318 up to the chord's tilt (cos ~ 1 - 1e-4).
    X = np.column_stack([np.ones(keep.sum()), ours[keep], sp[keep]])
    coef, *_ = np.linalg.lstsq(X, defl[keep], rcond=None)
    assert coef[1] == pytest.approx(prov["px_per_m"] / 1318, rel=0.01)  # measured 0.13% off
    rms_px = np.sqrt(np.mean((defl[keep] - X @ coef) ** 2)) * 1318
    # What is left is the tracker's pixel noise that a 20-node centreline does not follow: measured 4.5 px
    # (1.0 mm); 8 px bounds it.
    assert rms_px < 8.0


def test_fitted_clamps_outside_the_tracked_span(tmp_path):
    # The spring is clamped at A_PX and B_PX but only u in [8 %, 90 %] of the chord is tracked (the image
    # border): the recording's ends are the extremes of the tracked part, while `ends="fit"` puts the
    # clamps where the fitted fundamental mode vanishes.
    u = np.linspace(0.08, 0.90, 100) * CHORD_PX
    path = tmp_path / "clamped_outside.mat"
    write_rec(path, [frame_points(a, u=u) for a in amps(30)])
    f = import_points(path, n_points=40, fps=100.0, length_m=LENGTH_M, ends="fit")
    a_fit, b_fit = np.asarray(f.meta["provenance"]["ends_px"])
    # A noise-free half sine sampled on 60 chord positions: the sine fit is exact up to interpolation of
    # the samples (PCHIP/linear, ~1e-3 of the amplitude), i.e. a fraction of a pixel on a 1880 px chord.
    assert_allclose(a_fit, A_PX, atol=1.0)
    assert_allclose(b_fit, B_PX, atol=1.0)
    assert f.meta["provenance"]["px_per_m"] == pytest.approx(PX_PER_M, rel=1e-3)
    # The field holds the observed positions only: evenly spaced over the tracked part of the chord (every
    # frame tracks all of it here), z measured from the first clamp, the clamps recorded as its span.
    assert f.span == (0.0, LENGTH_M)
    z_frac = f.z / LENGTH_M
    # the tracked extremes are the end positions, to the clamp fit's fraction of a pixel (1e-3 of the chord)
    assert_allclose(z_frac[[0, -1]], [0.08, 0.90], atol=1e-3)
    assert_allclose(np.diff(f.z), np.diff(f.z)[0], rtol=1e-9)
    assert f.mask.all() and not f.pinned.any()  # no clamp columns, no never-observed columns
    truth = np.outer(amps(30), np.sin(np.pi * z_frac)) / PX_PER_M
    assert_allclose(f.s, truth, atol=1.0 / PX_PER_M)
    assert f.meta["provenance"]["observed_m"] == [f.z[0], f.z[-1]]
    # with the recording's ends the same data have zero deflection at the tracked extremes instead
    g = import_points(path, n_points=40, fps=100.0, length_m=LENGTH_M, ends="recording")
    assert g.meta["provenance"]["px_per_m"] < 0.85 * PX_PER_M


def test_fit_is_the_default_and_recording_keeps_the_end_positions(tmp_path):
    u = np.linspace(0.08, 0.90, 100) * CHORD_PX
    path = tmp_path / "clamped_outside.mat"
    write_rec(path, [frame_points(a, u=u) for a in amps(30)])
    f = import_points(path, n_points=12, length_m=LENGTH_M)
    assert f.meta["provenance"]["ends"] == "fit" and not f.observes_ends
    g = import_points(path, n_points=12, length_m=LENGTH_M, ends="recording")
    assert g.span == (0.0, LENGTH_M) == (g.z[0], g.z[-1]) and g.observes_ends
    assert g.pinned[[0, -1]].all()


@pytest.mark.parametrize("name", ["rightdown.mat", "leftdown.mat"])
@pytest.mark.parametrize("frames", [(102, 301), (302, 501), (502, 701)])
def test_fit_import_of_the_shared_recordings(shared_data_dir, name, frames):
    f = import_points(shared_data_dir / name, frames=frames)
    lo, hi = f.span
    assert (lo, hi) == (0.0, 0.4191)
    assert lo < f.z[0] and f.z[-1] < hi
    # every frame has 100 distinct points, so every frame observes every position: no masked entry, no
    # column that is a boundary condition
    assert f.mask.all() and not f.pinned.any()
    # the clamps lie outside the image: the tracked part starts 1 to 3 cm from each clamp
    assert 0.005 < f.z[0] < 0.04 and 0.005 < hi - f.z[-1] < 0.04
