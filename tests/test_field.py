"""DeflectionField: validation, file format, helpers, NMSE."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

import piml_casadi.field as field_mod
from piml_casadi import ConfigError, DataError, DeflectionField, FieldError, FieldFileError, nmse
from piml_casadi.field import SCHEMA_VERSION


def make_field(T: int = 12, N: int = 7, *, seed: int = 0, masked: bool = True, **meta) -> DeflectionField:
    rng = np.random.default_rng(seed)
    t = np.arange(T) / 226.0
    z = np.linspace(0.0, 0.4191, N)
    s = rng.normal(scale=0.01, size=(T, N))
    mask = np.ones((T, N), bool)
    if masked:
        mask[3, 2] = False
        mask[5] = False
        s[3, 2] = np.nan
        s[5] = 123.0  # junk under the mask: ignored and stored as NaN
    m = {"fps": 226.0, "source": "test", "provenance": {"frames": list(range(100, 100 + T))}}
    m.update(meta)
    return DeflectionField(t=t, z=z, s=s, mask=mask, meta=m)


def assert_same_field(a: DeflectionField, b: DeflectionField) -> None:
    assert_array_equal(a.t, b.t)
    assert_array_equal(a.z, b.z)
    assert_array_equal(a.s, b.s)  # NaN compares equal in assert_array_equal
    assert_array_equal(a.mask, b.mask)
    assert a.mask.dtype == bool and b.mask.dtype == bool
    assert a.meta == b.meta


# ---------------------------------------------------------------------- construction


def test_construction_normalises_and_fills_meta():
    f = make_field()
    assert (f.n_frames, f.n_points) == (12, 7)
    assert f.fps == 226.0 and f.meta["units"] == {"t": "s", "z": "m", "s": "m"}
    assert np.isnan(f.s[5]).all() and np.isnan(f.s[3, 2])
    assert np.isfinite(f.s[f.mask]).all()
    assert f.length == pytest.approx(0.4191)
    assert f.duration == pytest.approx(11 / 226.0)
    assert_array_equal(f.frame_numbers, np.arange(100, 112))
    assert "frames=12" in repr(f)


def test_default_mask_is_finiteness_and_defaults():
    s = np.ones((3, 4))
    s[1, 1] = np.nan
    f = DeflectionField(t=[0, 1, 2], z=[0, 1, 2, 3], s=s)
    assert_array_equal(f.mask, np.isfinite(s))
    assert f.meta["fps"] is None and f.meta["source"] == "unknown" and f.meta["provenance"] == {}
    assert_array_equal(f.frame_numbers, [0, 1, 2])


def test_fps_is_stored_as_float():
    f = DeflectionField(t=[0, 1], z=[0, 1], s=np.zeros((2, 2)), meta={"fps": np.int64(100)})
    assert f.fps == 100.0 and type(f.fps) is float


T3, Z4 = np.arange(3.0), np.linspace(0, 1, 4)
S34 = np.zeros((3, 4))
NAN_S = S34.copy()
NAN_S[1, 2] = np.nan
INF_S = S34.copy()
INF_S[0, 0] = np.inf


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"t": np.zeros((3, 1))}, "`t` must be a non-empty 1-D"),
        ({"t": [], "s": np.zeros((0, 4))}, "`t` must be a non-empty 1-D"),
        ({"z": [0.0], "s": np.zeros((3, 1))}, "`z` must be a 1-D array of at least 2"),
        ({"z": np.zeros((2, 2))}, "`z` must be a 1-D array"),
        ({"t": [0, np.nan, 2]}, "`t` and `z` must be finite"),
        ({"z": [0, 1, np.inf, 3]}, "`t` and `z` must be finite"),
        ({"t": [0, 2, 1]}, "`t` must be strictly increasing"),
        ({"t": [0, 1, 1]}, "`t` must be strictly increasing"),
        ({"z": [0, 1, 0.5, 2]}, "`z` must be strictly increasing"),
        ({"z": [0, 1, 1, 2]}, "`z` must be strictly increasing"),
        ({"s": np.zeros((4, 3))}, r"`s` must have shape \(len\(t\), len\(z\)\)"),
        ({"s": np.zeros(12)}, "`s` must have shape"),
        ({"mask": np.ones((3, 3), bool)}, "`mask` must have the shape of `s`"),
        ({"mask": np.ones((3, 4), int)}, "`mask` must be boolean"),
        ({"mask": np.ones((3, 4), float)}, "`mask` must be boolean"),
        ({"s": NAN_S, "mask": np.ones((3, 4), bool)}, "NaN or infinite values where `mask` is True"),
        ({"s": INF_S, "mask": np.ones((3, 4), bool)}, "NaN or infinite values where `mask` is True"),
        ({"meta": {"fps": 0}}, "must be a positive number"),
        ({"meta": {"fps": -226.0}}, "must be a positive number"),
        ({"meta": {"fps": np.nan}}, "must be a positive number"),
        ({"meta": {"fps": np.inf}}, "must be a positive number"),
        ({"meta": {"fps": "226"}}, "must be a positive number"),
        ({"meta": {"fps": True}}, "must be a positive number"),
        ({"meta": [("fps", 1.0)]}, "`meta` must be a mapping"),
        ({"meta": {"provenance": [1, 2]}}, r"`meta\['provenance'\]` must be a mapping"),
        ({"meta": {"source": object()}}, "`meta` must be JSON-serialisable"),
        ({"t": ["a", "b", "c"]}, "`t` must be an array of numbers"),
        ({"s": S34 + 1j}, "`s` must be real"),
    ],
)
def test_validation_errors(kwargs, match):
    args = {"t": T3, "z": Z4, "s": S34}
    args.update(kwargs)
    with pytest.raises(FieldError, match=match):
        DeflectionField(**args)


def test_field_error_is_a_value_error():
    # Callers that catch ValueError keep working (the package's errors subclass built-ins).
    with pytest.raises(ValueError):
        DeflectionField(t=[1, 0], z=[0, 1], s=np.zeros((2, 2)))


def test_inputs_not_modified_and_not_aliased():
    t = np.arange(4.0)
    z = np.linspace(0, 1, 3)
    s = np.arange(12.0).reshape(4, 3)
    mask = np.ones((4, 3), bool)
    mask[1, 1] = False
    prov = {"frames": [10, 11, 12, 13], "note": {"nested": [1]}}
    meta = {"fps": 4.0, "provenance": prov}
    copies = [a.copy() for a in (t, z, s, mask)]
    prov_copy = json.loads(json.dumps(prov))
    f = DeflectionField(t=t, z=z, s=s, mask=mask, meta=meta)
    for a, c in zip((t, z, s, mask), copies):
        assert_array_equal(a, c)
    assert prov == prov_copy and set(meta) == {"fps", "provenance"}  # caller's meta not filled in
    # Changing the inputs afterwards does not change the field ...
    s[0, 0] = -1.0
    prov["note"]["nested"].append(2)
    assert f.s[0, 0] == 0.0 and f.meta["provenance"]["note"]["nested"] == [1]
    # ... and the field's arrays are read-only.
    for a in (f.t, f.z, f.s, f.mask):
        with pytest.raises(ValueError):
            a[0] = 0


def test_replace_revalidates_and_rejects_unknown_fields():
    f = make_field()
    g = f.replace(meta={"fps": 100.0})
    assert g.fps == 100.0 and f.fps == 226.0
    with pytest.raises(FieldError):
        f.replace(t=f.t[::-1])
    with pytest.raises(TypeError, match="unexpected fields"):
        f.replace(speed=1)


# ---------------------------------------------------------------------- file format


def test_round_trip_is_exact(tmp_path):
    f = make_field(meta_tuple=(1, 2), numpy_scalar=np.float32(0.5))
    path = f.save(tmp_path / "f.npz")
    assert path == tmp_path / "f.npz"
    g = DeflectionField.load(path)
    assert_same_field(f, g)
    assert g.meta["meta_tuple"] == [1, 2]  # normalised to JSON at construction, so equal after load
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_file_is_plain_npz_readable_without_the_package(tmp_path):
    f = make_field()
    f.save(tmp_path / "f.npz")
    with np.load(tmp_path / "f.npz", allow_pickle=False) as data:
        assert set(data.files) == {"t", "z", "s", "mask", "span", "meta"}
        assert_array_equal(data["span"], f.span)
        meta = json.loads(str(data["meta"]))
        assert meta["schema_version"] == SCHEMA_VERSION and meta["fps"] == 226.0
        assert meta["units"] == {"t": "s", "z": "m", "s": "m"}
        assert data["s"].dtype == np.float64 and data["mask"].dtype == bool


def test_save_overwrites_only_with_a_complete_file(tmp_path, monkeypatch):
    path = tmp_path / "f.npz"
    f = make_field()
    f.save(path)
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(field_mod.np, "savez_compressed", boom)
    with pytest.raises(OSError, match="disk full"):
        make_field(seed=1).save(path)
    assert path.read_bytes() == before  # the old file is intact
    with pytest.raises(OSError):
        f.save(tmp_path / "new.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.npz"]  # no partial or temporary file


def test_failing_write_leaves_no_file(tmp_path, monkeypatch):
    """An error in the middle of writing the bytes (after the temp file exists) removes the temp file."""
    import pathlib

    real = pathlib.Path.write_bytes

    def half_write(self, data):
        real(self, data[: len(data) // 2])
        raise OSError("interrupted")

    monkeypatch.setattr(pathlib.Path, "write_bytes", half_write)
    with pytest.raises(OSError, match="interrupted"):
        make_field().save(tmp_path / "f.npz")
    assert list(tmp_path.iterdir()) == []


def test_save_into_missing_directory(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        make_field().save(tmp_path / "nodir" / "f.npz")
    assert list(tmp_path.iterdir()) == []


def _write_npz(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _good_arrays(meta: dict | None = None) -> dict:
    f = make_field()
    m = dict(f.meta, schema_version=SCHEMA_VERSION) if meta is None else meta
    return {"t": f.t, "z": f.z, "s": f.s, "mask": f.mask, "span": np.asarray(f.span), "meta": np.array(json.dumps(m))}


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda p: None, "does not exist"),
        (lambda p: p.write_bytes(b"not a zip file at all"), "damaged or not an .npz"),
        (lambda p: p.write_bytes(b""), "damaged or not an .npz"),
        (lambda p: p.write_bytes(b"PK\x03\x04" + b"\x00" * 40), "damaged or not an .npz"),
        (lambda p: _write_npz(p, **{k: v for k, v in _good_arrays().items() if k != "s"}), r"missing arrays \['s'\]"),
        (lambda p: _write_npz(p, t=np.zeros(2)), "missing arrays"),
        (lambda p: _write_npz(p, **dict(_good_arrays(), meta=np.array("{not json"))), "damaged"),
        (lambda p: _write_npz(p, **dict(_good_arrays(), meta=np.array("[1, 2]"))), "must be a JSON object"),
        (lambda p: _write_npz(p, **_good_arrays({"fps": 1.0})), "schema_version None"),
        (lambda p: _write_npz(p, **_good_arrays({"schema_version": 3, "fps": 1.0})), "schema_version 3"),
        (lambda p: _write_npz(p, **_good_arrays({"schema_version": True, "fps": 1.0})), "schema_version True"),
        (lambda p: _write_npz(p, **{k: v for k, v in _good_arrays().items() if k != "span"}), r"missing array \['span'\]"),
        (lambda p: _write_npz(p, **dict(_good_arrays(), span=np.array([0.1, 0.2]))), "holds an invalid field.*span"),
        (lambda p: _write_npz(p, **_good_arrays({"schema_version": "1"})), "schema_version '1'"),
        (
            lambda p: _write_npz(p, **dict(_good_arrays(), t=np.array([0.0, 1.0]))),
            "holds an invalid field",
        ),
        (
            lambda p: _write_npz(p, **dict(_good_arrays(), s=np.full((12, 7), np.nan))),
            "holds an invalid field",
        ),
        (lambda p: _write_npz(p, **dict(_good_arrays(), t=np.array([{}] * 12, dtype=object))), "damaged"),
    ],
    ids=[
        "missing-file", "garbage", "empty", "bad-zip", "missing-s", "missing-most", "meta-not-json",
        "meta-not-object", "no-version", "version-3", "version-bool", "missing-span", "span-inside-z", "version-str", "short-t", "nan-under-mask", "pickled",
    ],
)
def test_load_errors(tmp_path, make, match):
    path = tmp_path / "f.npz"
    make(path)
    with pytest.raises(FieldFileError, match=match):
        DeflectionField.load(path)


def test_truncated_file_is_damaged(tmp_path):
    path = tmp_path / "f.npz"
    make_field(T=50, N=20, masked=False).save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(FieldFileError):
        DeflectionField.load(path)
    with zipfile.ZipFile(tmp_path / "g.npz", "w") as zf:  # a zip, but not of arrays
        zf.writestr("t.npy", b"junk")
    with pytest.raises(FieldFileError):
        DeflectionField.load(tmp_path / "g.npz")


# ---------------------------------------------------------------------- select_frames / split


def test_select_frames_keeps_source_numbering():
    f = make_field(T=12)
    g = f.select_frames(2, 10, 3)
    assert_array_equal(g.t, f.t[2:10:3])
    assert_array_equal(g.s, f.s[2:10:3])
    assert_array_equal(g.mask, f.mask[2:10:3])
    assert_array_equal(g.frame_numbers, [102, 105, 108])
    h = g.select_frames(1, None)  # positions are relative to g; numbers stay the recording's
    assert_array_equal(h.frame_numbers, [105, 108])
    assert_array_equal(f.select_frames(-2).frame_numbers, [110, 111])
    assert f.meta["provenance"]["frames"] == list(range(100, 112))  # f unchanged


@pytest.mark.parametrize(("args", "match"), [((5, 5), "is empty"), ((20, None), "is empty"), ((0, 5, 0), "`step` must be >= 1")])
def test_select_frames_errors(args, match):
    with pytest.raises(DataError, match=match):
        make_field().select_frames(*args)


def test_split_is_contiguous_and_complete():
    f = make_field(T=199, N=5, masked=False)
    train, test = f.split(0.8)
    assert (train.n_frames, test.n_frames) == (159, 40)  # round(0.8 * 199) = 159
    assert_array_equal(np.concatenate([train.t, test.t]), f.t)
    assert_array_equal(np.vstack([train.s, test.s]), f.s)
    assert train.t[-1] < test.t[0]
    assert_array_equal(test.frame_numbers, np.arange(259, 299))


@pytest.mark.parametrize("frac", [0.0, 1.0, -0.1, 1.5])
def test_split_rejects_bad_fraction(frac):
    with pytest.raises(DataError, match="must be in"):
        make_field().split(frac)


def test_split_rejects_too_short_field():
    with pytest.raises(DataError, match="too short"):
        make_field(T=2, masked=False).split(0.5)
    with pytest.raises(DataError, match="too short"):
        make_field(T=10, masked=False).split(0.99)  # nothing left to test


# ---------------------------------------------------------------------- resample_z


def _cubic(z):
    return 0.3 - 1.2 * z + 2.5 * z**2 - 4.0 * z**3


def test_resample_of_a_cubic_is_exact():
    z = np.sort(np.r_[0.0, np.random.default_rng(3).uniform(0, 1, 8), 1.0])  # uneven grid
    t = np.arange(3.0)
    s = np.vstack([_cubic(z) * (k + 1) for k in range(3)])
    f = DeflectionField(t=t, z=z, s=s)
    zn = np.linspace(0, 1, 57)
    g = f.resample_z(zn)
    # A not-a-knot cubic spline reproduces a cubic exactly; 1e-12 leaves room for rounding only.
    assert_allclose(g.s, np.vstack([_cubic(zn) * (k + 1) for k in range(3)]), atol=1e-12)
    assert g.mask.all()
    assert_array_equal(g.z, zn)
    h = f.resample_z(9)
    assert_allclose(h.z, np.linspace(0, 1, 9))
    assert_allclose(h.s[0], _cubic(h.z), atol=1e-12)


def test_resample_at_the_same_positions_is_the_identity():
    f = make_field(masked=False)
    assert_allclose(f.resample_z(f.z).s, f.s, atol=1e-15)


def test_resample_respects_the_mask():
    z = np.linspace(0, 1, 6)
    s = np.vstack([_cubic(z)] * 3)
    mask = np.ones_like(s, bool)
    mask[0, :2] = False  # valid span of frame 0 starts at z = 0.4
    mask[1, :5] = False  # frame 1 has one valid entry only: nothing to interpolate
    mask[2, 3] = False  # an inner gap is bridged by the spline through the valid entries
    f = DeflectionField(t=[0, 1, 2], z=z, s=s, mask=mask)
    zn = np.linspace(0, 1, 11)
    g = f.resample_z(zn)
    assert_array_equal(g.mask[0], zn >= 0.4 - 1e-12)
    assert not g.mask[1].any() and np.isnan(g.s[1]).all()
    assert g.mask[2].all()
    assert_allclose(g.s[0, g.mask[0]], _cubic(zn[g.mask[0]]), atol=1e-12)  # 4 valid points: still a cubic
    assert_allclose(g.s[2], _cubic(zn), atol=1e-12)


@pytest.mark.parametrize(
    ("z_new", "match"),
    [
        (1, "at least 2 positions"),
        (np.array([0.0, 0.5, 0.4]), "strictly increasing"),
        (np.array([0.5]), "strictly increasing"),
        (np.array([-0.1, 0.5]), "within the field's span"),
        (np.array([0.1, 0.5]) + 0.4191, "within the field's span"),
    ],
)
def test_resample_errors(z_new, match):
    with pytest.raises(DataError, match=match):
        make_field().resample_z(z_new)


# ---------------------------------------------------------------------- nmse


def test_nmse_reference_values():
    f = make_field(masked=True)
    obs = f.s
    valid = f.mask
    assert nmse(obs, f) == 0.0
    mean_forecast = np.where(valid, np.nanmean(obs), np.nan)
    assert nmse(mean_forecast, f) == pytest.approx(1.0, rel=1e-12)
    var = np.var(obs[valid])
    c = 0.003
    # A constant offset c adds c^2 to the mean squared error.
    assert nmse(np.where(valid, obs + c, 0.0), f) == pytest.approx(c**2 / var, rel=1e-10)
    # Scale invariance: metres or millimetres give the same NMSE.
    g = f.replace(s=f.s * 1000)
    assert nmse(np.where(valid, (obs + c) * 1000, 0.0), g) == pytest.approx(c**2 / var, rel=1e-10)
    # A field as forecast, and plain arrays as observations.
    assert nmse(f, f) == 0.0
    assert nmse(mean_forecast, obs) == pytest.approx(1.0, rel=1e-12)


def test_nmse_mask_restricts_the_entries():
    f = make_field(masked=False)
    m = np.zeros(f.s.shape, bool)
    m[:6] = True
    fc = f.s.copy()
    fc[6:] = np.nan  # unscored entries may hold anything
    assert nmse(fc, f, mask=m) == 0.0
    mean6 = np.where(m, f.s[:6].mean(), np.nan)
    assert nmse(mean6, f, mask=m) == pytest.approx(1.0, rel=1e-12)


@pytest.mark.parametrize(
    ("forecast", "observed", "mask", "match"),
    [
        (np.zeros((2, 3)), np.ones((3, 2)), None, "differs from observed shape"),
        (np.full((2, 2), np.nan), np.array([[1.0, 2.0], [3.0, 4.0]]), None, "NaN or infinite"),
        (np.zeros((2, 2)), np.full((2, 2), np.nan), None, "every observation is masked"),
        (np.zeros((2, 2)), np.ones((2, 2)), None, "zero variance"),
        (np.zeros((2, 2)), np.array([[1.0, 2.0], [3.0, 4.0]]), np.zeros((2, 2), bool), "every observation"),
        (np.zeros((2, 2)), np.array([[1.0, 2.0], [3.0, 4.0]]), np.ones((2, 3), bool), "`mask` must be a boolean"),
        (np.zeros((2, 2)), np.array([[1.0, 2.0], [3.0, 4.0]]), np.ones((2, 2)), "`mask` must be a boolean"),
    ],
)
def test_nmse_errors(forecast, observed, mask, match):
    with pytest.raises(DataError, match=match):
        nmse(forecast, observed, mask)


def test_pinned_columns():
    s = np.array([[0.0, 0.1, 0.0, np.nan], [0.0, -0.2, 0.0, np.nan]])
    f = DeflectionField(t=[0.0, 0.1], z=[0.0, 0.1, 0.2, 0.3], s=s)
    np.testing.assert_array_equal(f.pinned, [True, False, True, False])  # never-observed is not pinned
    zero = DeflectionField(t=[0.0, 0.1], z=[0.0, 0.1], s=np.zeros((2, 2)))
    assert not zero.pinned.any()  # all zero: nothing to tell a boundary from the data


# ------------------------------------------------------------------------------------------ span
def _partial(T: int = 12, N: int = 7) -> DeflectionField:
    """A field that observes only the inner part of its span (a spring clamped outside the image)."""
    rng = np.random.default_rng(5)
    z = np.linspace(0.03, 0.38, N)
    return DeflectionField(t=np.arange(T) / 226.0, z=z, s=rng.normal(scale=0.01, size=(T, N)),
                           meta={"fps": 226.0}, span=(0.0, 0.4191))


def test_span_defaults_to_the_end_positions():
    f = make_field()
    assert f.span == (0.0, 0.4191) and f.observes_ends
    assert f.span_length == f.length
    assert isinstance(f.span[0], float)


def test_span_round_trip_and_kept_by_derived_fields(tmp_path):
    f = _partial()
    assert not f.observes_ends and f.span_length == 0.4191 and f.length == pytest.approx(0.35)
    g = DeflectionField.load(f.save(tmp_path / "f.npz"))
    assert g.span == f.span
    assert_same_field(f, g)
    assert f.select_frames(2, 8).span == f.span
    assert all(part.span == f.span for part in f.split(0.5))
    assert f.replace(s=f.s * 2).span == f.span
    assert f.resample_z(5).span == f.span
    assert f.resample_z(np.linspace(0.1, 0.2, 4)).span == f.span


@pytest.mark.parametrize(
    ("span", "match"),
    [
        ((0.05, 0.4191), "must enclose"),  # first fixed end after the first position
        ((0.0, 0.3), "must enclose"),
        ((0.4191, 0.0), "must enclose"),
        ((0.0, np.inf), "two finite"),
        ((0.0,), "two finite"),
        ((0.0, 0.1, 0.2), "two finite"),
        ("ab", "array of numbers"),
        ((0.0, 1j), "real"),
    ],
)
def test_span_validation(span, match):
    f = _partial()
    with pytest.raises(FieldError, match=match):
        DeflectionField(t=f.t, z=f.z, s=f.s, span=span)


def test_replace_z_outside_the_span_is_an_error():
    f = _partial()
    with pytest.raises(FieldError, match="must enclose"):
        f.replace(z=f.z + 0.1)


def test_schema_1_file_loads_with_the_end_positions_as_its_span(tmp_path):
    """A file written before fields recorded their span: no `span` array, schema_version 1."""
    f = make_field()
    arrays = {"t": f.t, "z": f.z, "s": f.s, "mask": f.mask,
              "meta": np.array(json.dumps(dict(f.meta, schema_version=1)))}
    _write_npz(tmp_path / "old.npz", **arrays)
    g = DeflectionField.load(tmp_path / "old.npz")
    assert_same_field(f, g)
    assert g.span == (float(f.z[0]), float(f.z[-1]))
    # read back, it is written in the current schema
    with np.load(g.save(tmp_path / "new.npz")) as data:
        assert json.loads(str(data["meta"]))["schema_version"] == SCHEMA_VERSION == 2
        assert_array_equal(data["span"], g.span)


def test_with_fixed_ends_adds_zero_columns_at_the_span_ends():
    f = _partial()
    s = f.s.copy()
    s[4] = np.nan  # a lost frame: its end entries are not observations either
    f = f.replace(s=s, mask=np.isfinite(s))
    g = f.with_fixed_ends()
    assert_array_equal(g.z, np.r_[0.0, f.z, 0.4191])
    assert g.span == f.span and g.observes_ends
    assert_array_equal(g.s[:, 1:-1], f.s)
    assert np.all(g.s[g.mask[:, 0], 0] == 0.0) and np.all(g.s[g.mask[:, -1], -1] == 0.0)
    assert_array_equal(g.mask[:, 0], f.mask.any(axis=1))
    assert g.pinned[[0, -1]].all() and not g.pinned[1:-1].any()
    assert g.with_fixed_ends() is g
    full = make_field()
    assert full.with_fixed_ends() is full
