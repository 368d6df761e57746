"""Bad input to every command: exit code 1, one line on stderr, no traceback, nothing written or changed.

One row per command and kind of bad input (missing, empty, truncated, wrong schema, NaN/Inf, wrong shapes,
out-of-range options, output = input, output directory with foreign files, unwritable output, interrupted
run). The tests run as any user, root included, whom permission bits do not stop, so an unwritable output
is one whose directory is a file. Every row runs the command in-process in a copy of one small workspace (a field, a fitted model, a
recording, a video, an earlier export and some files of the user's) and then checks the whole workspace
tree, hidden files included, byte for byte and mode for mode. An interrupted run exits with 130 (the
shell's code for SIGINT) instead of 1 and says it was interrupted; everything else is the same.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from piml_casadi import DeflectionField, StringConfig, simulate_string
from piml_casadi.cli import main as cli_main
from piml_casadi.gp import GPdPHS, GPdPHSConfig, save_model
from mpc_demo._cli import main as demo_main


# ----------------------------------------------------------------------------- the workspace
def _forge_model(src: Path, dst: Path, **changes) -> None:
    """Write a copy of a model file with some arrays replaced (np.savez: plain arrays, no pickle)."""
    with np.load(src, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    for k, v in changes.items():
        arrays[k] = v(arrays[k]) if callable(v) else v
    np.savez(dst, **arrays)


def _with(a: np.ndarray, index, value) -> np.ndarray:
    a = np.array(a, dtype=float)
    a[index] = value
    return a


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """The files every row starts from; each test works on its own copy."""
    ws = tmp_path_factory.mktemp("workspace")
    sim = simulate_string(StringConfig(n_points=20, duration=120 / 226, noise_std=0.001, seed=1))
    sim.field.save(ws / "field.npz")
    model = GPdPHS(GPdPHSConfig(n_slices=14, n_opt_slices=8, n_nodes=20, damping="structural")).fit(sim.field)
    save_model(model, ws / "model.npz")
    _forge_model(ws / "model.npz", ws / "nan_weights.npz", weights=lambda w: _with(w, (0, 0), np.nan))
    _forge_model(ws / "model.npz", ws / "nan_noise.npz", noise_diag=lambda n: _with(n, 0, np.nan))
    _forge_model(ws / "model.npz", ws / "bad_centres.npz", centres=lambda c: c[:, :1])
    _forge_model(ws / "model.npz", ws / "huge_shape.npz", M_shape=np.array([10**7, 10**7]))
    # A recording in the tracked-points layout: 30 frames of 100 points on a 1000 px chord.
    x = np.linspace(0, 1000, 100)
    xy = np.vstack([np.column_stack([x, 500 - 200 * np.cos(k / 3) * np.sin(np.pi * x / 1000)]) for k in range(30)])
    frame_index = np.repeat(np.arange(30), 100)
    scipy.io.savemat(ws / "rec.mat", {"x": xy[:, 0][None], "y": xy[:, 1][None], "z": frame_index[None]})
    scipy.io.savemat(ws / "huge_index.mat", {"x": xy[:, 0][None], "y": xy[:, 1][None],
                                             "z": np.where(frame_index == 29, 1e10, frame_index)[None]})
    # Damaged copies and files of the wrong kind.
    for name in ("field.npz", "model.npz", "rec.mat"):
        data = (ws / name).read_bytes()
        (ws / f"trunc_{name}").write_bytes(data[: len(data) // 2])
    for name in ("empty.npz", "empty.mat", "empty.avi"):
        (ws / name).write_bytes(b"")
    (ws / "text.avi").write_text("not a video\n")
    (ws / "notes.txt").write_text("the user's notes\n")
    (ws / "afile").write_text("a file where a directory is expected\n")
    os.symlink("field.npz", ws / "field_sym.npz")
    os.chmod(ws / "notes.txt", 0o600)  # a mode the checks would notice being reset
    # A directory of the user's with foreign files, and one that holds the model.
    (ws / "proj").mkdir()
    (ws / "proj" / "notes.txt").write_text("x\n")
    (ws / "theirs").mkdir()
    (ws / "theirs" / "nominal_lstm.json").write_text('{"mine": true}\n')  # same name, not a training result
    (ws / "work").mkdir()
    shutil.copy(ws / "model.npz", ws / "work" / "model.npz")
    assert cli_main(["render", str(ws / "field.npz"), "-o", str(ws / "video.avi"), "--width", "320", "--height", "180",
                     "--no-progress"]) == 0
    # An earlier export, and one the user has since put a file into.
    assert cli_main(["export", str(ws / "model.npz"), "-o", str(ws / "prev"), "--horizon", "5"]) == 0
    shutil.copytree(ws / "prev", ws / "prev_notes")
    (ws / "prev_notes" / "notes.txt").write_text("mine\n")
    data = (ws / "video.avi").read_bytes()
    (ws / "trunc_video.avi").write_bytes(data[: len(data) // 2])
    return ws


def _tree(root: Path) -> dict[str, tuple]:
    """Every entry under ``root`` (hidden ones too): kind, mode and content hash or link target."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = p.lstat()
            rel = str(p.relative_to(root))
            if stat.S_ISLNK(st.st_mode):
                out[rel] = ("link", os.readlink(p))
            elif stat.S_ISDIR(st.st_mode):
                out[rel] = ("dir", stat.S_IMODE(st.st_mode))
            else:
                out[rel] = ("file", stat.S_IMODE(st.st_mode), hashlib.sha256(p.read_bytes()).hexdigest())
    return out


# ----------------------------------------------------------------------------- the matrix
@dataclass(frozen=True)
class Case:
    """One row: which program, its arguments (relative to the workspace), what the message must name."""

    program: str  # "piml-casadi" or "mpc_demo"
    argv: tuple[str, ...]
    match: str  # a word of the one-line message, lower case
    interrupt: str | None = None  # "module:attribute" made to raise KeyboardInterrupt

    @property
    def command(self) -> str:
        return self.argv[0] if self.program == "piml-casadi" else "mpc_demo"


P, D = "piml-casadi", "mpc_demo"
CASES = {
    # simulate: no input; options and the output
    "simulate/out-of-range": Case(P, ("simulate", "string", "-o", "out.npz", "--points", "1"), "points"),
    "simulate/nan-option": Case(P, ("simulate", "string", "-o", "out.npz", "--duration", "nan"), "duration"),
    "simulate/wrong-extension": Case(P, ("simulate", "string", "-o", "out.txt"), ".npz"),
    "simulate/unwritable": Case(P, ("simulate", "string", "-o", "afile/out.npz"), "afile"),
    "simulate/missing-dir": Case(P, ("simulate", "string", "-o", "nodir/out.npz"), "nodir"),
    "simulate/interrupted": Case(P, ("simulate", "string", "-o", "out.npz", "--duration", "0.2"), "interrupted",
                                 interrupt="piml_casadi.sim:simulate_string"),
    # import-points
    "import-points/missing": Case(P, ("import-points", "missing.mat", "-o", "out.npz"), "missing.mat"),
    "import-points/empty": Case(P, ("import-points", "empty.mat", "-o", "out.npz"), "empty.mat"),
    "import-points/truncated": Case(P, ("import-points", "trunc_rec.mat", "-o", "out.npz"), "trunc_rec.mat"),
    "import-points/wrong-schema": Case(P, ("import-points", "field.npz", "-o", "out.npz"), ".mat"),
    "import-points/huge-frame-index": Case(P, ("import-points", "huge_index.mat", "-o", "out.npz"), "frame"),
    "import-points/nan-option": Case(P, ("import-points", "rec.mat", "-o", "out.npz", "--fps", "nan"), "fps"),
    "import-points/out-of-range": Case(P, ("import-points", "rec.mat", "-o", "out.npz", "--points", "1"), "points"),
    "import-points/huge-point-count": Case(P, ("import-points", "rec.mat", "-o", "out.npz", "--points", "1000000000"),
                                           "points"),
    "import-points/output-is-input": Case(P, ("import-points", "rec.mat", "-o", "rec.mat"), "rec.mat"),
    "import-points/wrong-extension": Case(P, ("import-points", "rec.mat", "-o", "x.txt"), ".npz"),
    "import-points/unwritable": Case(P, ("import-points", "rec.mat", "-o", "afile/out.npz"), "afile"),
    # fit
    "fit/missing": Case(P, ("fit", "missing.npz", "-o", "out.npz"), "missing.npz"),
    "fit/empty": Case(P, ("fit", "empty.npz", "-o", "out.npz"), "empty.npz"),
    "fit/truncated": Case(P, ("fit", "trunc_field.npz", "-o", "out.npz"), "trunc_field.npz"),
    "fit/wrong-schema": Case(P, ("fit", "model.npz", "-o", "out.npz"), "model.npz"),
    "fit/output-is-input": Case(P, ("fit", "field.npz", "-o", "field.npz"), "input"),
    "fit/output-is-input-hardlink": Case(P, ("fit", "field.npz", "-o", "field_link.npz"), "input"),
    "fit/output-is-input-symlink": Case(P, ("fit", "field.npz", "-o", "field_sym.npz"), "input"),
    "fit/wrong-extension": Case(P, ("fit", "field.npz", "-o", "model.txt"), ".npz"),
    "fit/more-points-than-the-field": Case(P, ("fit", "field.npz", "-o", "out.npz", "--points", "40"), "points"),
    "fit/interrupted": Case(P, ("fit", "field.npz", "-o", "out.npz"), "interrupted",
                            interrupt="piml_casadi.gp:GPdPHS.fit"),
    # predict
    "predict/missing-model": Case(P, ("predict", "missing.npz", "--from", "field.npz", "--horizon", "0.05",
                                      "-o", "out.npz"), "missing.npz"),
    "predict/truncated-model": Case(P, ("predict", "trunc_model.npz", "--from", "field.npz", "--horizon", "0.05",
                                        "-o", "out.npz"), "trunc_model.npz"),
    "predict/wrong-schema": Case(P, ("predict", "field.npz", "--from", "field.npz", "--horizon", "0.05",
                                     "-o", "out.npz"), "field.npz"),
    "predict/nan-weights": Case(P, ("predict", "nan_weights.npz", "--from", "field.npz", "--horizon", "0.05",
                                    "-o", "out.npz"), "weights"),
    "predict/nan-noise": Case(P, ("predict", "nan_noise.npz", "--from", "field.npz", "--horizon", "0.05",
                                  "-o", "out.npz"), "noise"),
    "predict/wrong-shape": Case(P, ("predict", "bad_centres.npz", "--from", "field.npz", "--horizon", "0.05",
                                    "-o", "out.npz"), "centres"),
    "predict/forged-size": Case(P, ("predict", "huge_shape.npz", "--from", "field.npz", "--horizon", "0.05",
                                    "-o", "out.npz"), "m_shape"),
    "predict/inf-duration": Case(P, ("predict", "model.npz", "--from", "field.npz", "--duration", "inf",
                                     "-o", "out.npz"), "duration"),
    "predict/nan-fps": Case(P, ("predict", "model.npz", "--from", "field.npz", "--horizon", "0.05", "--fps", "nan",
                                "-o", "out.npz"), "fps"),
    "predict/zero-fps": Case(P, ("predict", "model.npz", "--from", "field.npz", "--horizon", "0.05", "--fps", "0",
                                 "-o", "out.npz"), "fps"),
    "predict/output-is-field": Case(P, ("predict", "model.npz", "--from", "field.npz", "--horizon", "0.05",
                                        "-o", "field.npz"), "input"),
    "predict/output-is-model": Case(P, ("predict", "model.npz", "--from", "field.npz", "--horizon", "0.05",
                                        "-o", "model.npz"), "input"),
    # export
    "export/missing": Case(P, ("export", "missing.npz", "-o", "out"), "missing.npz"),
    "export/truncated": Case(P, ("export", "trunc_model.npz", "-o", "out"), "trunc_model.npz"),
    "export/nan-weights": Case(P, ("export", "nan_weights.npz", "-o", "out"), "weights"),
    "export/foreign-files": Case(P, ("export", "model.npz", "-o", "proj"), "proj"),
    "export/reads-from-target": Case(P, ("export", "work/model.npz", "-o", "work"), "work"),
    "export/working-directory": Case(P, ("export", "model.npz", "-o", "."), "."),
    "export/foreign-file-in-earlier-export": Case(P, ("export", "model.npz", "-o", "prev_notes", "--horizon", "5"),
                                                  "notes.txt"),
    "export/interrupted-over-earlier-export": Case(P, ("export", "model.npz", "-o", "prev", "--horizon", "5"),
                                                   "interrupted", interrupt="piml_casadi.export._write:_permissions"),
    "export/target-is-file": Case(P, ("export", "model.npz", "-o", "afile"), "afile"),
    "export/unstable-dt": Case(P, ("export", "model.npz", "-o", "out", "--dt", "10"), "dt"),
    "export/out-of-range": Case(P, ("export", "model.npz", "-o", "out", "--horizon", "0"), "horizon"),
    "export/compiler-fails": Case(P, ("export", "model.npz", "-o", "out", "--codegen", "--compiler", "false"),
                                  "false"),
    # evaluate
    "evaluate/missing": Case(P, ("evaluate", "missing.npz"), "missing.npz"),
    "evaluate/truncated": Case(P, ("evaluate", "trunc_field.npz"), "trunc_field.npz"),
    "evaluate/out-of-range": Case(P, ("evaluate", "field.npz", "--train-frac", "2"), "train-frac"),
    "evaluate/plot-extension": Case(P, ("evaluate", "field.npz", "--plot", "x.txt"), ".png"),
    "evaluate/unwritable-plot": Case(P, ("evaluate", "field.npz", "--plot", "afile/x.png"), "afile"),
    # render
    "render/missing": Case(P, ("render", "missing.npz", "-o", "out.avi"), "missing.npz"),
    "render/wrong-schema": Case(P, ("render", "model.npz", "-o", "out.avi"), "model.npz"),
    "render/wrong-extension": Case(P, ("render", "field.npz", "-o", "out.txt"), "out.txt"),
    "render/nan-option": Case(P, ("render", "field.npz", "-o", "out.avi", "--noise", "nan"), "noise"),
    "render/out-of-range": Case(P, ("render", "field.npz", "-o", "out.avi", "--width", "0"), "frame size"),
    "render/interrupted": Case(P, ("render", "field.npz", "-o", "out.avi", "--width", "64", "--height", "36"),
                               "interrupted", interrupt="piml_casadi.vision:render_video"),
    # extract
    "extract/missing": Case(P, ("extract", "missing.avi", "-o", "out.npz", "--length-m", "0.42"), "missing.avi"),
    "extract/empty": Case(P, ("extract", "empty.avi", "-o", "out.npz", "--length-m", "0.42"), "empty.avi"),
    "extract/not-a-video": Case(P, ("extract", "text.avi", "-o", "out.npz", "--length-m", "0.42"), "text.avi"),
    "extract/output-is-input": Case(P, ("extract", "video.avi", "-o", "video.avi", "--length-m", "0.42"), "video.avi"),
    "extract/out-of-range": Case(P, ("extract", "video.avi", "-o", "out.npz", "--points", "1", "--length-m", "0.42"), "points"),
    "extract/preview-extension": Case(P, ("extract", "video.avi", "-o", "out.npz", "--preview", "x.txt", "--length-m", "0.42"), "x.txt"),
    # detect
    "detect/missing": Case(P, ("detect", "missing.npz"), "missing.npz"),
    "detect/out-of-range": Case(P, ("detect", "field.npz", "--delta", "2"), "delta"),
    "detect/plot-extension": Case(P, ("detect", "field.npz", "--plot", "x.txt"), ".png"),
    "detect/plot-is-the-input": Case(P, ("detect", "rec.mat", "--plot", "rec.mat"), ".png"),
    # run-pnp
    "run-pnp/missing": Case(P, ("run-pnp", "missing.mat"), "missing.mat"),
    "run-pnp/out-of-range": Case(P, ("run-pnp", "rec.mat", "--every", "0"), "every"),
    "run-pnp/plot-extension": Case(P, ("run-pnp", "rec.mat", "--plot", "x.txt"), ".png"),
    # train-nominal
    "train-nominal/missing-dir": Case(P, ("train-nominal", "--out", "nodir"), "nodir"),
    "train-nominal/out-is-file": Case(P, ("train-nominal", "--out", "afile"), "afile"),
    "train-nominal/foreign-model-files": Case(P, ("train-nominal", "--out", "theirs", "--epochs", "1"), "theirs",
                                              interrupt="piml_casadi.nominal._train:_dataset"),
    "train-nominal/out-of-range": Case(P, ("train-nominal", "--out", "proj", "--epochs", "0"), "epochs"),
    # the demo
    "mpc_demo/output-missing-dir": Case(D, ("--output", "nodir/x.json", "--no-plot"), "nodir"),
    "mpc_demo/output-extension": Case(D, ("--output", "x.txt", "--no-plot"), ".json"),
    "mpc_demo/plot-is-file": Case(D, ("--plot", "afile"), "afile"),
    "mpc_demo/missing-recording": Case(D, ("--recording", "missing.mat", "--no-plot"), "missing.mat"),
    "mpc_demo/out-of-range": Case(D, ("--episodes", "0", "--no-plot"), "episodes"),
    "mpc_demo/interrupted": Case(D, ("--episodes", "1", "--planners", "oracle", "--plot", "figs"), "interrupted",
                                 interrupt="mpc_demo._cli:run_episode"),
}


def _interrupt(monkeypatch, spec: str) -> None:
    """Make ``module:attr`` (or ``module:Class.method``) raise KeyboardInterrupt, as a Ctrl-C there would."""
    import importlib

    module_name, attr = spec.split(":")
    obj = importlib.import_module(module_name)
    *owners, name = attr.split(".")
    for owner in owners:
        obj = getattr(obj, owner)

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(obj, name, boom)


@pytest.mark.parametrize("key", list(CASES))
def test_bad_input_is_one_line_and_changes_nothing(key, workspace, tmp_path, monkeypatch, capfd):
    case = CASES[key]
    ws = tmp_path / "ws"
    shutil.copytree(workspace, ws, symlinks=True)
    os.link(ws / "field.npz", ws / "field_link.npz")  # a second name of the same inode (copytree splits links)
    before = _tree(ws)
    monkeypatch.chdir(ws)
    if case.interrupt:
        _interrupt(monkeypatch, case.interrupt)
    argv = list(case.argv)
    if case.program == P and "--no-progress" not in argv and case.command in {"render", "extract", "train-nominal"}:
        argv.append("--no-progress")
    code = cli_main(argv) if case.program == P else demo_main([*argv, "--no-progress"])
    out, err = capfd.readouterr()
    lines = err.strip().splitlines()
    assert "Traceback" not in err
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    prog = f"piml-casadi {case.command}" if case.program == P else "python -m mpc_demo"
    if case.match == "interrupted":
        assert code == 130 and lines[0].startswith(f"{prog}: interrupted")
    else:
        assert code == 1 and lines[0].startswith(f"{prog}: error: ")
        assert case.match.lower() in lines[0].lower(), lines[0]
    assert _tree(ws) == before


def test_a_reader_closing_stdout_early_gives_no_traceback(tmp_path):
    """``piml-casadi ... --json | head -0``: the closed pipe ends the command quietly, its file complete."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "piml_casadi.cli", "simulate", "string", "-o", "s.npz",
                             "--duration", "0.2", "--json"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()  # closed before the command prints: its first write meets a broken pipe
    err = proc.stderr.read().decode()
    assert proc.wait() == 1 and "Traceback" not in err and "BrokenPipe" not in err, err
    assert DeflectionField.load(tmp_path / "s.npz").n_frames > 0
