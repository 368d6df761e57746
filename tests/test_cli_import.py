"""``piml-casadi import-points``: output, JSON, and one-line errors that write nothing."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from numpy.testing import assert_array_equal

from piml_casadi import DeflectionField, import_points
from piml_casadi.cli import main

JSON_KEYS = {"frames", "points", "fps", "duration_s", "max_abs_deflection_m", "masked_frames"}


@pytest.fixture
def rec(tmp_path) -> Path:
    """A 30-frame synthetic recording: a 200 px half-sine on a horizontal 1000 px chord, 100 points a frame."""
    x = np.linspace(0, 1000, 100)
    frames = [np.column_stack([x, 500 - 200 * np.cos(k / 3) * np.sin(np.pi * x / 1000)]) for k in range(30)]
    xy = np.vstack(frames)
    z = np.repeat(np.arange(30), 100)
    path = tmp_path / "rec.mat"
    scipy.io.savemat(path, {"x": xy[:, 0][None], "y": xy[:, 1][None], "z": z[None]})
    return path


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_json_output_and_file(capsys, tmp_path, rec):
    out_path = tmp_path / "field.npz"
    code, out, err = run(capsys, "import-points", str(rec), "-o", str(out_path), "--frames", "5:25",
                         "--points", "11", "--fps", "100", "--length-m", "1.0", "--json")
    assert code == 0 and err == ""
    data = json.loads(out)
    assert JSON_KEYS <= set(data)
    assert (data["frames"], data["points"], data["fps"]) == (20, 11, 100.0)
    assert data["duration_s"] == pytest.approx(19 / 100)
    assert data["masked_frames"] == 0 and data["repeated_frames"] == 0
    assert (data["first_frame"], data["last_frame"]) == (5, 24)
    # 200 px on a 1000 px chord of 1 m: the peak |deflection| is 0.2 m * max |cos(k / 3)| over k = 5..24
    # (k = 9 gives |cos 3| = 0.98999) at the node z = 0.5, which falls between two tracked points 10 px
    # apart; PCHIP there errs by a few hundredths of a pixel (measured 0.025 px), so allow 0.05 px.
    peak = 0.2 * np.abs(np.cos(np.arange(5, 25) / 3)).max()
    assert data["max_abs_deflection_m"] == pytest.approx(peak, abs=0.05 / 1000)
    f = DeflectionField.load(out_path)
    g = import_points(rec, frames=(5, 25), n_points=11, fps=100.0, length_m=1.0)
    assert_array_equal(f.s, g.s)
    assert f.meta == g.meta
    assert data["output"] == str(out_path)


def test_text_output_is_one_line(capsys, tmp_path, rec):
    code, out, err = run(capsys, "import-points", str(rec), "-o", str(tmp_path / "f.npz"))
    assert code == 0 and err == ""
    assert out.count("\n") == 1 and out.startswith(f"wrote {tmp_path / 'f.npz'}: 30 frames (0..29) x 20 points")


def test_masked_frames_counts_frames_with_any_masked_entry(capsys, tmp_path):
    x = np.linspace(0, 1000, 100)
    frames = [np.column_stack([x, 500 - 100 * np.sin(np.pi * x / 1000)]) for _ in range(6)]
    frames[2] = frames[2][[0, 0, 50, 99]]  # 3 distinct points: masked
    frames[4] = frames[4][:60]  # the right 40% is not tracked: some entries masked
    xy = np.vstack(frames)
    z = np.concatenate([np.full(len(p), k) for k, p in enumerate(frames)])
    path = tmp_path / "rec.mat"
    scipy.io.savemat(path, {"x": xy[:, 0][None], "y": xy[:, 1][None], "z": z[None]})
    # the tracked ends as the fixed ends: the positions run over the whole chord, so the untracked part of
    # frame 4 is masked (with the default `--ends fit` the positions are those every frame covers)
    code, out, _ = run(capsys, "import-points", str(path), "-o", str(tmp_path / "f.npz"), "--ends", "recording",
                       "--json")
    assert code == 0 and json.loads(out)["masked_frames"] == 2


def test_paper_window(capsys, tmp_path, shared_data_dir):
    out_path = tmp_path / "rightdown.npz"
    code, out, err = run(capsys, "import-points", str(shared_data_dir / "rightdown.mat"), "-o", str(out_path),
                         "--frames", "102:301", "--points", "20", "--json")
    assert code == 0 and err == ""
    data = json.loads(out)
    assert (data["frames"], data["points"], data["masked_frames"]) == (199, 20, 0)
    assert data["duration_s"] == pytest.approx(198 / 226)
    # With the fitted clamps (the default ends) the chord is longer than between the tracked ends, so the
    # same pixels are fewer metres: measured 87.9 mm, against 99 mm with the tracked ends as the fixed ends
    # (see test_recordings.test_paper_window).
    assert 0.08 < data["max_abs_deflection_m"] < 0.095
    assert data["span_m"] == [0.0, 0.4191] and 0.3 < data["length_m"] < 0.4191
    f = DeflectionField.load(out_path)
    assert f.s.shape == (199, 20)
    assert f.span == (0.0, 0.4191) and not f.pinned.any()
    assert_array_equal(f.frame_numbers, np.arange(102, 301))
    code, out, _ = run(capsys, "import-points", str(shared_data_dir / "rightdown.mat"), "-o", str(out_path),
                       "--frames", "102:301", "--mask-repeated", "--json")
    data = json.loads(out)
    assert code == 0 and data["masked_frames"] == data["repeated_frames"] == 82


# ---------------------------------------------------------------------- bad input


def _mat(path: Path, **arrays) -> Path:
    scipy.io.savemat(path, arrays)
    return path


BAD = [
    ("missing-file", lambda d, rec: [str(d / "nope.mat")], "does not exist"),
    ("not-a-mat", lambda d, rec: [str((d / "x.mat").write_text("hello") and d / "x.mat")], "not a readable MATLAB"),
    ("no-xyz", lambda d, rec: [str(_mat(d / "a.mat", u=np.zeros(3), v=np.zeros(3)))], "missing array(s)"),
    ("no-y", lambda d, rec: [str(_mat(d / "a.mat", x=np.zeros(3), z=np.zeros(3)))], "missing array(s) ['y']"),
    ("unequal", lambda d, rec: [str(_mat(d / "a.mat", x=np.zeros(5), y=np.zeros(4), z=np.zeros(5)))],
     "must have equal length"),
    ("frames-beyond-end", lambda d, rec: [str(rec), "--frames", "0:31"], "outside the recording"),
    ("frames-start-beyond", lambda d, rec: [str(rec), "--frames", "40:"], "outside the recording"),
    ("frames-reversed", lambda d, rec: [str(rec), "--frames", "9:3"], "needs B > A"),
    ("frames-negative", lambda d, rec: [str(rec), "--frames=-1:3"], "must be non-negative"),
    ("frames-garbage", lambda d, rec: [str(rec), "--frames", "a:b"], "must hold integers"),
    ("points-2", lambda d, rec: [str(rec), "--points", "2"], "`n_points` must be an integer >= 3"),
    ("points-0", lambda d, rec: [str(rec), "--points", "0"], "`n_points` must be an integer >= 3"),
    ("fps-0", lambda d, rec: [str(rec), "--fps", "0"], "`fps` must be a positive"),
    ("length-neg", lambda d, rec: [str(rec), "--length-m", "-1"], "`length_m` must be a positive"),
]


@pytest.mark.parametrize(("make", "match"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_input_gives_one_line_and_writes_nothing(capsys, tmp_path, rec, make, match):
    work = tmp_path / "work"
    work.mkdir()
    args = make(work, rec)
    before = sorted(p.name for p in work.iterdir())
    out_path = work / "out.npz"
    code, out, err = run(capsys, "import-points", *args, "-o", str(out_path), "--json")
    assert code == 1 and out == ""
    assert err.count("\n") == 1 and err.startswith("piml-casadi import-points: error: ")
    assert match in err
    assert sorted(p.name for p in work.iterdir()) == before  # nothing written, no temporary file


@pytest.mark.parametrize(
    ("target", "match"),
    [("nodir/out.npz", "does not exist; create it first"), ("adir", "it is a directory")],
)
def test_unwritable_output(capsys, tmp_path, rec, target, match):
    (tmp_path / "adir").mkdir()
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    code, out, err = run(capsys, "import-points", str(rec), "-o", str(tmp_path / target))
    assert code == 1 and out == ""
    assert err.count("\n") == 1 and match in err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_failed_import_keeps_an_existing_output(capsys, tmp_path, rec):
    out_path = tmp_path / "f.npz"
    assert run(capsys, "import-points", str(rec), "-o", str(out_path))[0] == 0
    before = out_path.read_bytes()
    code, _, err = run(capsys, "import-points", str(rec), "-o", str(out_path), "--frames", "0:99")
    assert code == 1 and "outside the recording" in err
    assert out_path.read_bytes() == before


def test_console_script_help():
    script = Path(sys.executable).parent / "piml-casadi"
    if not script.exists():
        pytest.skip(f"console script not installed beside {sys.executable} (pip install -e . creates it)")
    res = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "import-points" in res.stdout
    res = subprocess.run([str(script), "import-points", "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0
    for flag in ("--frames", "--points", "--fps", "--length-m", "--json", "-o"):
        assert flag in res.stdout
