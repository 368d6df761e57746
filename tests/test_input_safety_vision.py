"""Inputs are never destroyed, forged recordings are refused, cut videos are reported, FFmpeg stays quiet.

Covers ``import-points``, ``extract``, ``render`` and ``simulate``. Every refusal is checked at the file
descriptor level (``capfd``), so a line FFmpeg wrote on stderr would be caught: exit code 1, exactly one
stderr line ``piml-casadi CMD: error: ...``, no traceback, every file of the work directory unchanged and
no new one. Videos are small renders of a short simulated string, made in the test's own directory.

FFmpeg's log level can only be set before the process opens its first video; the package's own video
input and output set it, and in this test process they are the first to open one.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from piml_casadi import DeflectionField, RecordingError, StringConfig, read_points, simulate_string
from piml_casadi.cli import main
from piml_casadi.vision import (
    ExtractConfig,
    RenderConfig,
    TruncatedVideoWarning,
    VIDEO_SUFFIXES,
    extract_video,
    render_video,
)

LENGTH = 0.4191
RENDER = RenderConfig(width=320, height=180)

# Read at collection, before this process opens a video: a level the user chose is kept by the package,
# and FFmpeg then logs as asked.
quiet_ffmpeg = pytest.mark.skipif(
    "OPENCV_FFMPEG_LOGLEVEL" in os.environ or "OPENCV_FFMPEG_DEBUG" in os.environ,
    reason="OPENCV_FFMPEG_LOGLEVEL or OPENCV_FFMPEG_DEBUG is set: FFmpeg logs as the environment asks",
)


# ----------------------------------------------------------------------------- files


def _recording(path: Path, *, n_frames: int = 30, z_last: float | None = None) -> Path:
    """Tracked points in the release's layout: (1, n) arrays x, y, z; 100 points a frame on a 1000 px chord."""
    x = np.linspace(0, 1000, 100)
    xy = np.vstack([np.column_stack([x, 500 - 200 * np.cos(k / 3) * np.sin(np.pi * x / 1000)])
                    for k in range(n_frames)])
    z = np.repeat(np.arange(n_frames), 100).astype(float)
    if z_last is not None:
        z[z == n_frames - 1] = z_last
    scipy.io.savemat(path, {"x": xy[:, 0][None], "y": xy[:, 1][None], "z": z[None]})
    return path


@pytest.fixture(scope="module")
def originals(tmp_path_factory) -> Path:
    """A recording, a field (23 frames) and its renders as .avi and .mp4, made once."""
    d = tmp_path_factory.mktemp("originals")
    _recording(d / "rec.mat")
    field = simulate_string(StringConfig(n_points=10, fps=226.0, duration=0.1, seed=0)).clean
    field.save(d / "field.npz")
    render_video(field, d / "video.avi", RENDER)
    render_video(field, d / "video.mp4", RENDER)
    return d


@pytest.fixture
def work(originals, tmp_path) -> Path:
    """A fresh copy of the originals, with second names (hard and symbolic links) of some of them."""
    w = tmp_path / "work"
    shutil.copytree(originals, w)
    os.link(w / "rec.mat", w / "rec_link.npz")
    os.symlink("rec.mat", w / "rec_sym.npz")
    os.link(w / "video.avi", w / "video_link.npz")
    os.link(w / "field.npz", w / "field_link.avi")
    os.link(w / "field.npz", w / "field_link.mp4")
    return w


def _cut(src: Path, dst: Path) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: len(data) // 2])
    return dst


def _snapshot(d: Path) -> dict[str, tuple]:
    """Every entry of ``d``, hidden ones included: link target, or file content."""
    out = {}
    for name in os.listdir(d):
        p = d / name
        out[name] = ("link", os.readlink(p)) if p.is_symlink() else ("file", p.read_bytes())
    return out


def _refused(capfd, work: Path, argv: list[str], match: str) -> str:
    """Run the CLI in ``work``; check the one-line refusal and that nothing changed. Returns the line."""
    cmd = argv[0]
    before = _snapshot(work)
    code = main(argv)
    out, err = capfd.readouterr()
    lines = err.splitlines()
    assert "Traceback" not in err
    assert code == 1 and out == ""
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    assert lines[0].startswith(f"piml-casadi {cmd}: error: "), lines[0]
    assert match in lines[0], lines[0]
    assert _snapshot(work) == before
    return lines[0]


@pytest.fixture
def no_work(monkeypatch):
    """Make the commands' actual work fail loudly, so a refusal is shown to come before it."""

    def boom(*args, **kwargs):
        raise AssertionError("the command started working before it checked its output")

    monkeypatch.setattr("piml_casadi.cli._import_points.import_points", boom)
    monkeypatch.setattr("piml_casadi.vision.extract_video", boom)
    monkeypatch.setattr("piml_casadi.vision.render_video", boom)
    monkeypatch.setattr("piml_casadi.sim.simulate_string", boom)


# ----------------------------------------------------------------------------- output = input, extensions

OUTPUTS = {
    # the output is one of the inputs: by name, hard link or symbolic link
    "import-points/same-name": (["import-points", "rec.mat", "-o", "rec.mat"], "rec.mat"),
    "import-points/hard-link": (["import-points", "rec.mat", "-o", "rec_link.npz"], "is the input"),
    "import-points/symlink": (["import-points", "rec.mat", "-o", "rec_sym.npz"], "is the input"),
    "extract/same-name": (["extract", "video.avi", "-o", "video.avi"], "video.avi"),
    "extract/hard-link": (["extract", "video.avi", "-o", "video_link.npz"], "is the input"),
    "extract/preview-is-input": (["extract", "video.avi", "-o", "out.npz", "--preview", "video.avi"], "is the input"),
    "extract/preview-is-output": (["extract", "video.avi", "-o", "field.npz", "--preview", "field_link.mp4"],
                                  "same file"),
    "render/same-name": (["render", "field.npz", "-o", "field.npz"], "field.npz"),
    "render/hard-link": (["render", "field.npz", "-o", "field_link.avi"], "is the input"),
    # wrong extensions
    "import-points/txt": (["import-points", "rec.mat", "-o", "x.txt"], "must end in .npz"),
    "extract/txt": (["extract", "video.avi", "-o", "x.txt"], "must end in .npz"),
    "extract/preview-txt": (["extract", "video.avi", "-o", "out.npz", "--preview", "x.txt"],
                            f"must end in {' or '.join(VIDEO_SUFFIXES)}"),
    "render/txt": (["render", "field.npz", "-o", "x.txt"], f"must end in {' or '.join(VIDEO_SUFFIXES)}"),
    "render/npz": (["render", "field.npz", "-o", "x.npz"], f"must end in {' or '.join(VIDEO_SUFFIXES)}"),
    "simulate/txt": (["simulate", "string", "-o", "x.txt"], "must end in .npz"),
    "simulate/no-extension": (["simulate", "string", "-o", "x"], "no extension"),
}


@pytest.mark.parametrize("key", list(OUTPUTS))
def test_bad_output_is_refused_before_any_work(key, work, capfd, monkeypatch, no_work):
    argv, match = OUTPUTS[key]
    monkeypatch.chdir(work)
    if argv[0] in ("extract", "render"):
        argv = [*argv, "--no-progress"]
    if argv[0] == "extract":
        argv = [*argv, "--length-m", str(LENGTH)]
    _refused(capfd, work, argv, match)


def test_real_recording_is_not_overwritten(shared_data_dir, tmp_path, capfd, monkeypatch):
    """``cp rightdown.mat in.mat; import-points in.mat -o in.mat`` leaves in.mat as it was."""
    shutil.copy(shared_data_dir / "rightdown.mat", tmp_path / "in.mat")
    monkeypatch.chdir(tmp_path)
    _refused(capfd, tmp_path, ["import-points", "in.mat", "-o", "in.mat"], "in.mat")
    assert (tmp_path / "in.mat").read_bytes() == (shared_data_dir / "rightdown.mat").read_bytes()


def test_good_outputs_still_work(work, capfd, monkeypatch):
    monkeypatch.chdir(work)
    assert main(["import-points", "rec.mat", "-o", "f.npz"]) == 0
    assert main(["simulate", "string", "-o", "s.NPZ", "--duration", "0.05"]) == 0  # extensions ignore case
    assert main(["render", "field.npz", "-o", "r.mp4", "--width", "320", "--height", "180", "--no-progress"]) == 0
    assert main(["extract", "video.avi", "-o", "e.npz", "--preview", "p.avi", "--length-m", str(LENGTH),
                 "--no-progress"]) == 0
    assert capfd.readouterr().err == ""
    assert DeflectionField.load(work / "s.NPZ").n_frames > 0


# ----------------------------------------------------------------------------- forged recordings

FORGED = {
    "frame-index-1e10": (lambda p: _recording(p, z_last=1e10), "frame index `z` goes up to 10000000000"),
    "frame-index-int64": (lambda p: scipy.io.savemat(p, {"x": np.zeros((1, 3)), "y": np.zeros((1, 3)),
                                                         "z": np.array([[0, 1, 2**62]], np.int64)}),
                          "frame index `z`"),
    "frame-index-beyond-rows": (lambda p: scipy.io.savemat(p, {"x": np.zeros((1, 3)), "y": np.zeros((1, 3)),
                                                               "z": np.array([[0, 1, 3]])}),
                                "from only 3 tracked points"),
    "matrix-x": (lambda p: scipy.io.savemat(p, {"x": np.zeros((30, 100)), "y": np.zeros((30, 100)),
                                                "z": np.repeat(np.arange(30), 100).reshape(30, 100)}),
                 "must be a vector"),
    "3-d-z": (lambda p: scipy.io.savemat(p, {"x": np.zeros(8), "y": np.zeros(8), "z": np.zeros((2, 2, 2))}),
              "must be a vector"),
    "huge-coordinate": (lambda p: scipy.io.savemat(p, {"x": np.array([[0.0, 1e300, 2.0]]), "y": np.zeros((1, 3)),
                                                       "z": np.zeros((1, 3))}),
                        "array `x` holds a coordinate beyond"),
    "huge-row": (lambda p: scipy.io.savemat(p, {"x": np.zeros((1, 3)), "y": np.array([[0.0, -2e6, 2.0]]),
                                                "z": np.zeros((1, 3))}),
                 "array `y` holds a coordinate beyond"),
}


@pytest.mark.parametrize("key", list(FORGED))
def test_forged_recording_is_refused(key, tmp_path, capfd, monkeypatch):
    make, match = FORGED[key]
    make(tmp_path / "rec.mat")
    with pytest.raises(RecordingError, match=re.escape(match)):
        read_points(tmp_path / "rec.mat")
    monkeypatch.chdir(tmp_path)
    t0 = time.perf_counter()
    _refused(capfd, tmp_path, ["import-points", "rec.mat", "-o", "out.npz"], match)
    assert time.perf_counter() - t0 < 5.0  # refused from the header of the arrays, nothing large allocated


def test_frame_order_and_gaps_are_accepted(tmp_path):
    """Rows need not be sorted by frame, and frames without points are allowed within the bound."""
    ordered = read_points(_recording(tmp_path / "a.mat"))
    data = scipy.io.loadmat(tmp_path / "a.mat")
    # Shuffle whole frames, keeping each frame's own rows in order (that order is the tracker's).
    perm = np.argsort(np.random.default_rng(1).permutation(30)[data["z"].ravel().astype(int)], kind="stable")
    scipy.io.savemat(tmp_path / "b.mat", {k: data[k][:, perm] for k in ("x", "y", "z")})
    shuffled = read_points(tmp_path / "b.mat")
    assert all(np.array_equal(p, q) for p, q in zip(ordered.points, shuffled.points))
    z = np.concatenate([np.zeros(100), np.full(100, 5.0)])
    scipy.io.savemat(tmp_path / "gaps.mat", {"x": np.tile(np.linspace(0, 1000, 100), 2)[None],
                                            "y": np.full((1, 200), 500.0), "z": z[None]})
    rec = read_points(tmp_path / "gaps.mat")
    assert rec.n_frames == 6 and [p.shape[0] for p in rec.points] == [100, 0, 0, 0, 0, 100]


# ----------------------------------------------------------------------------- cut videos


@quiet_ffmpeg
def test_cut_avi_warns_and_reports_the_frames(work, capfd):
    cut = _cut(work / "video.avi", work / "cut.avi")
    out = work / "cut.npz"
    code = main(["extract", str(cut), "-o", str(out), "--length-m", str(LENGTH), "--json", "--no-progress"])
    stdout, err = capfd.readouterr()
    assert code == 0  # the frames that were read are valid
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("piml-casadi extract: warning: "), err
    data = json.loads(stdout)
    assert data["frames_expected"] == 23 and 0 < data["frames_decoded"] < 23 and data["truncated"] is True
    assert data["frames"] == data["frames_decoded"]
    assert f"Only {data['frames_decoded']} of the 23 frames" in lines[0]
    prov = DeflectionField.load(out).meta["provenance"]
    assert (prov["frames_expected"], prov["frames_decoded"]) == (23, data["frames_decoded"])


def test_cut_avi_api_warning(work):
    cut = _cut(work / "video.avi", work / "cut.avi")
    with pytest.warns(TruncatedVideoWarning, match="cut or damaged"):
        res = extract_video(cut, ExtractConfig(length_m=LENGTH))
    assert res.truncated and res.frames_expected == 23 and res.frames_decoded == res.field.n_frames < 23


def test_complete_video_is_not_truncated(work, capfd):
    with warnings.catch_warnings():
        warnings.simplefilter("error", TruncatedVideoWarning)
        res = extract_video(work / "video.avi", ExtractConfig(length_m=LENGTH))
    assert not res.truncated and res.frames_expected == res.frames_decoded == 23
    code = main(["extract", str(work / "video.mp4"), "-o", str(work / "e.npz"), "--length-m", str(LENGTH),
                 "--json", "--no-progress"])
    stdout, err = capfd.readouterr()
    assert code == 0 and err == ""
    data = json.loads(stdout)
    assert (data["frames_decoded"], data["frames_expected"], data["truncated"]) == (23, 23, False)


# ----------------------------------------------------------------------------- damaged files: only our line


def _corrupt(src: Path, dst: Path) -> Path:
    """Flip bytes all through an AVI's frame data (the header before the ``movi`` list stays readable)."""
    data = bytearray(src.read_bytes())
    for i in range(data.index(b"movi") + 64, len(data), 97):
        data[i] ^= 0x55
    dst.write_bytes(bytes(data))
    return dst


DAMAGED = {
    "cut-mp4": (lambda w: _cut(w / "video.mp4", w / "bad.mp4"), "Cannot read video"),
    "corrupt-avi": (lambda w: _corrupt(w / "video.avi", w / "bad.avi"), "none could be decoded"),
    "text-as-mp4": (lambda w: ((w / "bad.mp4").write_text("not a video\n" * 20), w / "bad.mp4")[1],
                    "Cannot read video"),
    "empty-avi": (lambda w: ((w / "bad.avi").write_bytes(b""), w / "bad.avi")[1], "Cannot read video"),
}


@quiet_ffmpeg
@pytest.mark.parametrize("key", list(DAMAGED))
def test_damaged_video_gives_only_our_line(key, work, capfd):
    make, match = DAMAGED[key]
    bad = make(work)
    capfd.readouterr()
    _refused(capfd, work, ["extract", str(bad), "-o", str(work / "out.npz"), "--length-m", str(LENGTH),
                           "--no-progress"], match)
