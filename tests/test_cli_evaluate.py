"""The ``evaluate``, ``fit`` and ``predict`` commands: output keys, round trip, and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from piml_casadi import DeflectionField
from piml_casadi.cli import main
from piml_casadi.sim import StringConfig, simulate_string

TINY = ["--slices", "6", "--samples", "3"]


@pytest.fixture(scope="module")
def field_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("ev") / "string.npz"
    simulate_string(StringConfig(n_points=12, duration=90 / 226, noise_std=0.001, seed=2)).field.save(path)
    return path


def _run(args, capsys):
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


def test_evaluate_json_has_the_documented_keys(field_path, tmp_path, capsys):
    png = tmp_path / "ev.png"
    code, out, _ = _run(["evaluate", str(field_path), "--points", "12", *TINY, "--plot", str(png), "--json"], capsys)
    assert code == 0
    data = json.loads(out)
    assert {"frames", "points", "train_frames", "test_frames", "methods"} <= set(data)
    n = DeflectionField.load(field_path).n_frames
    assert data["frames"] == n and data["train_frames"] == round(0.8 * n) and data["test_frames"] == n - round(0.8 * n)
    assert set(data["methods"]) == {"gp-dphs", "linear-wave", "vanilla-gp", "dmd"}
    for r in data["methods"].values():
        assert {"nmse", "coverage_2sigma", "fit_s", "forecast_s"} <= set(r)
        assert r["nmse"] >= 0
    assert data["methods"]["gp-dphs"]["damping"] in ("viscous", "structural")
    assert data["methods"]["gp-dphs"]["c"] >= 0
    # The simulated string's fundamental is near 4 Hz and lightly damped: both physics models report it.
    for m in ("gp-dphs", "linear-wave"):
        fund = data["methods"][m]["fundamental"]
        assert 3.0 < fund["frequency_hz"] < 5.0 and 0 <= fund["decay_rate"] < 5.0
    assert data["methods"]["dmd"]["coverage_2sigma"] is None
    assert 0 <= data["methods"]["gp-dphs"]["coverage_2sigma"] <= 1
    assert png.stat().st_size > 1000


def test_evaluate_horizon_tests_on_the_last_frames(field_path, capsys):
    n = DeflectionField.load(field_path).n_frames
    code, out, _ = _run(["evaluate", str(field_path), *TINY, "--methods", "linear-wave,dmd", "--horizon", "30",
                         "--json"], capsys)
    assert code == 0
    data = json.loads(out)
    assert (data["train_frames"], data["test_frames"]) == (n - 30, 30)


def test_fit_then_predict_round_trip(field_path, tmp_path, capsys):
    model = tmp_path / "m.npz"
    code, out, _ = _run(["fit", str(field_path), "-o", str(model), "--points", "12", "--json"], capsys)
    assert code == 0 and json.loads(out)["c"] >= 0
    fc = tmp_path / "fc.npz"
    code, out, _ = _run(["predict", str(model), "--from", str(field_path), "--horizon", "0.05", "-o", str(fc),
                         "--samples", "3", "--json"], capsys)
    assert code == 0
    assert json.loads(out)["frames"] == round(0.05 * 226)
    f = DeflectionField.load(fc)
    with np.load(fc) as d:
        assert d["std"].shape == f.s.shape and np.all(d["std"] >= 0)
    assert f.t[0] > DeflectionField.load(field_path).t[-1]


def _bad_npz(tmp_path, name, **changes):
    f = simulate_string(StringConfig(n_points=8, duration=30 / 226, noise_std=0.001, seed=0)).field
    arrays = {"t": f.t, "z": f.z, "s": f.s.copy(), "mask": f.mask.copy(),
              "meta": np.array(json.dumps(dict(f.meta, schema_version=1)))}
    arrays.update(changes)
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("case,match", [
    ("few", "too short"),
    ("frac0", "train-frac"),
    ("frac15", "train-frac"),
    ("allmasked", "masked"),
    ("horizon0", "--horizon"),
    ("horizonlong", "shorter horizon"),
    ("both", "not both"),
    ("nan", "NaN"),
    ("method", "methods"),
])
def test_evaluate_bad_input(case, match, field_path, tmp_path, capsys):
    args = ["evaluate", str(field_path), "--points", "12", *TINY, "--methods", "linear-wave"]
    if case == "few":
        small = tmp_path / "few.npz"
        DeflectionField.load(field_path).select_frames(0, 2).save(small)
        args[1] = str(small)
    elif case == "frac0":
        args += ["--train-frac", "0"]
    elif case == "frac15":
        args += ["--train-frac", "1.5"]
    elif case == "horizon0":
        args += ["--horizon", "0"]
    elif case == "horizonlong":
        args += ["--horizon", str(DeflectionField.load(field_path).n_frames - 1)]
    elif case == "both":
        args += ["--horizon", "10", "--train-frac", "0.5"]
    elif case == "allmasked":
        f = DeflectionField.load(field_path)
        mask = f.mask.copy()
        mask[round(0.8 * f.n_frames):] = False
        path = tmp_path / "masked.npz"
        f.replace(mask=mask).save(path)
        args[1] = str(path)
    elif case == "nan":
        s = DeflectionField.load(field_path).s.copy()
        s[3, 4] = np.nan
        f = DeflectionField.load(field_path)
        path = _bad_npz(tmp_path, "nan.npz", t=f.t, z=f.z, s=s, mask=np.ones_like(f.mask))
        args[1] = str(path)
    elif case == "method":
        args[-1] = "linear-wave,kalman"
    before = set(tmp_path.iterdir())
    code, _, err = _run(args + ["--plot", str(tmp_path / "never.png")], capsys)
    assert code == 1
    assert match in err and len(err.strip().splitlines()) == 1
    assert set(tmp_path.iterdir()) == before  # nothing written


def test_predict_rejects_a_model_of_another_version(field_path, tmp_path, capsys):
    model = tmp_path / "m.npz"
    assert main(["fit", str(field_path), "-o", str(model), "--points", "12"]) == 0
    with np.load(model) as d:
        arrays = {k: d[k] for k in d.files}
    meta = json.loads(str(arrays["meta"]))
    meta["version"] = 99
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "v99.npz", **arrays)
    capsys.readouterr()
    out = tmp_path / "fc.npz"
    code, _, err = _run(["predict", str(tmp_path / "v99.npz"), "--from", str(field_path), "--horizon", "0.05",
                         "-o", str(out)], capsys)
    assert code == 1 and "version 99" in err and not out.exists()


def test_a_field_is_used_at_the_positions_it_holds(field_path, tmp_path, capsys):
    code, out, _ = _run(["evaluate", str(field_path), "--methods", "dmd", "--json"], capsys)
    assert code == 0 and json.loads(out)["points"] == DeflectionField.load(field_path).n_points
    model = tmp_path / "m.npz"
    for command in (["fit", str(field_path), "-o", str(model)], ["evaluate", str(field_path), "--methods", "dmd"]):
        code, _, err = _run(command + ["--points", "20"], capsys)
        assert code == 1 and "a field of 12 points" in err and len(err.strip().splitlines()) == 1
    assert not model.exists()


def test_fit_and_predict_on_a_field_that_observes_part_of_its_span(tmp_path, capsys):
    """A field cropped to its inner positions, the span kept: the model is the whole string, the forecast
    is at the field's positions and records the same fixed ends."""
    sim = simulate_string(StringConfig(n_points=14, duration=90 / 226, noise_std=0.001, seed=2)).field
    part = sim.replace(z=sim.z[2:-2], s=sim.s[:, 2:-2], mask=sim.mask[:, 2:-2])
    path = part.save(tmp_path / "part.npz")
    model = tmp_path / "m.npz"
    assert _run(["fit", str(path), "-o", str(model)], capsys)[0] == 0
    fc = tmp_path / "fc.npz"
    code, _, _ = _run(["predict", str(model), "--from", str(path), "--horizon", "0.02", "-o", str(fc), "--samples",
                       "3"], capsys)
    assert code == 0
    f = DeflectionField.load(fc)
    assert f.span == part.span == sim.span and np.array_equal(f.z, part.z)
    # the file holds the string between the span's ends, not between the crop's
    with np.load(model) as d:
        meta = json.loads(str(d["meta"]))
    assert meta["length"] == pytest.approx(sim.span_length) and meta["z0"] == 0.0
