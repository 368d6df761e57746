"""CLI tests of ``piml-casadi detect`` and ``piml-casadi train-nominal``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from piml_casadi import DeflectionField
from piml_casadi.cli import main
from piml_casadi.sim import simulate_stick, simulate_string

KEYS = {"delta", "threshold", "calibration_size", "windows", "flags", "ood", "first_ood_frame"}


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def stick_npz(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("f") / "stick.npz"
    simulate_stick(seed=777, duration=0.5).save(p)
    return p


@pytest.fixture(scope="module")
def string_npz(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("f") / "string.npz"
    # frames numbered from 300 (as if cut from a longer recording): the output must use that numbering
    f = simulate_string(n_points=20, duration=0.5).field
    meta = dict(f.meta, provenance=dict(f.meta["provenance"], frames=list(range(300, 300 + f.n_frames))))
    f.replace(meta=meta).save(p)
    return p


def test_detect_json_in_distribution(stick_npz: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(["detect", str(stick_npz), "--json"], capsys)
    assert code == 0
    data = json.loads(out)
    assert set(data) == KEYS
    assert data["ood"] is False and data["first_ood_frame"] is None
    from piml_casadi.nominal import load_nominal

    assert data["delta"] == 0.05 and data["calibration_size"] == load_nominal().meta["calibration"]["n_trajectories"]
    assert len(data["windows"]) == 114 - 14  # 0.5 s at 226 fps = 114 frames, windows of 15
    assert data["flags"] == sum(w["flag"] for w in data["windows"])
    assert data["windows"][0]["start_frame"] == 0 and data["windows"][0]["end_frame"] == 14


def test_detect_json_ood_in_own_numbering(string_npz: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "scores.png"
    code, out, _ = _run(["detect", str(string_npz), "--json", "--delta", "0.1", "--plot", str(png)], capsys)
    assert code == 0
    data = json.loads(out)
    assert data["ood"] is True and data["delta"] == 0.1
    assert 300 + 14 <= data["first_ood_frame"] <= 300 + 20
    assert data["windows"][0]["start_frame"] == 300
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".scores.png*"))  # no temporary file left behind


def test_detect_frames_option_on_npz(string_npz: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(["detect", str(string_npz), "--json", "--frames", "320:360"], capsys)
    assert code == 0
    data = json.loads(out)
    assert data["windows"][0]["start_frame"] == 320 and data["windows"][-1]["end_frame"] == 359


def test_detect_text_output(string_npz: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(["detect", str(string_npz)], capsys)
    assert code == 0 and "OOD declared at frame" in out


@pytest.mark.parametrize("name", ["rightdown", "leftdown"])
def test_detect_recording_from_frame_102(name: str, shared_data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(["detect", str(shared_data_dir / f"{name}.mat"), "--frames", "102:400", "--json"], capsys)
    assert code == 0
    data = json.loads(out)
    assert data["ood"] is True and 102 + 14 <= data["first_ood_frame"] <= 102 + 20
    assert data["windows"][-1]["ood"] is True


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--delta", "0"], "delta"),
        (["--delta", "1.5"], "delta"),
        (["--switch-delta", "1"], "switch_delta"),
        (["--run-length", "0"], "run_length"),
        (["--frames", "5:3"], "B > A"),
        (["--plot", "out.txt"], ".png"),
    ],
)
def test_detect_bad_options(stick_npz: Path, extra: list[str], match: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(["detect", str(stick_npz), *extra], capsys)
    assert code == 1 and match in err and "Traceback" not in err


def test_detect_bad_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    short = tmp_path / "short.npz"
    simulate_stick(duration=0.05).save(short)  # 12 frames < one window of 15
    code, _, err = _run(["detect", str(short)], capsys)
    assert code == 1 and "one window needs 15" in err
    thin = tmp_path / "thin.npz"
    DeflectionField(t=np.arange(20) / 226, z=[0.0, 0.4], s=np.zeros((20, 2))).save(thin)
    code, _, err = _run(["detect", str(thin)], capsys)
    assert code == 1 and "at least 3" in err
    other = tmp_path / "x.csv"
    other.write_text("1,2\n")
    code, _, err = _run(["detect", str(other)], capsys)
    assert code == 1 and ".npz" in err
    code, _, err = _run(["detect", str(tmp_path / "missing.npz")], capsys)
    assert code == 1 and "does not exist" in err


def test_detect_damaged_model(stick_npz: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from piml_casadi.nominal import default_model_dir

    d = tmp_path / "model"
    d.mkdir()
    for f in default_model_dir().glob("nominal_lstm*"):
        shutil.copy(f, d / f.name)
    (d / "nominal_lstm.pt").write_bytes((d / "nominal_lstm.pt").read_bytes()[:-10])
    code, _, err = _run(["detect", str(stick_npz), "--model", str(d)], capsys)
    assert code == 1 and "SHA-256" in err


def test_train_nominal_cli_and_small_calibration_warning(stick_npz: Path, tmp_path: Path, capsys) -> None:
    code, out, _ = _run(
        ["train-nominal", "--out", str(tmp_path), "--trajectories", "2", "--epochs", "1", "--calibration", "5",
         "--hidden", "8", "--no-progress", "--json"],
        capsys,
    )
    assert code == 0
    data = json.loads(out)
    assert Path(data["weights"]).is_file() and data["epochs"] == 1
    # 5 calibration windows cannot support delta = 0.05 (needs 19): threshold +inf, with a warning
    with pytest.warns(UserWarning, match="at least 19 calibration windows"):
        code, out, _ = _run(["detect", str(stick_npz), "--model", str(tmp_path), "--switch-delta", "0.2", "--json"], capsys)
    assert code == 0
    data = json.loads(out)
    assert data["threshold"] is None and data["flags"] == 0 and data["ood"] is False and data["calibration_size"] == 5


def test_train_nominal_help_defaults_match_config() -> None:
    from piml_casadi.cli._train_nominal import HELP_DEFAULTS
    from piml_casadi.nominal import TrainConfig

    c = TrainConfig()
    assert HELP_DEFAULTS == {
        "trajectories": c.n_trajectories, "epochs": c.epochs, "calibration": c.n_calibration,
        "hidden": c.lstm.hidden, "layers": c.lstm.layers, "seed": c.seed, "camera_noise": c.camera_noise,
    }


def test_train_nominal_bad_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(["train-nominal", "--out", str(tmp_path), "--epochs", "0"], capsys)
    assert code == 1 and "epochs" in err
    code, _, err = _run(["train-nominal", "--out", str(tmp_path / "nope")], capsys)
    assert code == 1 and "existing, writable directory" in err
