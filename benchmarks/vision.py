"""Benchmark: camera to deflection field, this package's extractor against the paper-style pipeline.

Renders a simulated plucked string (``piml_casadi.sim``) with the synthetic camera at 1280 x 720 in each
look (sensor noise sigma 6, mp4v compression) into a temporary folder:

* ``closed``: the closed-pitch coil (the renderer's default);
* ``open``: an open-pitch coil, a helix of 1.8 mm wire with a pitch of one coil diameter (1.42 cm);
* ``closed_all`` / ``open_all``: the same with the chord tilted by 4 degrees, a cluttered background of
  non-red objects and a grey pole crossing in front of the spring for 30 frames;

then times and scores, in one run and side by side:

* ``decode``: decoding alone (OpenCV, the floor of any pipeline reading the file);
* ``piml``: :func:`piml_casadi.vision.extract_video` (threaded decoding, strip around the previous
  curve, soft HSV score, sub-pixel centroids, ends found in the first frames);
* ``paper``: the paper's public pipeline re-written here: hard HSV threshold, 5 x 5 dilate and erode
  twice, skeletonisation (scikit-image), and 100 skeleton pixels chosen in the first frame and matched
  frame to frame by nearest neighbour; every 5th point is a position (20, as in the paper). It gets the
  same threaded decoder and, to its advantage, the true ends.

Throughput is frames per second including decoding (median over repeats). Error is the RMS distance
across the chord from the true axis (the curve the coil is wound around) in pixels, over the frames the
pole does not hide: ``field`` treats each output position as fixed (as a deflection field does; the
paper's points slide along the spring), ``curve`` scores each point at its own position along the chord
(localisation only). For ``piml`` both are the error of its unmasked entries; the masked fractions of
the visible and of the hidden positions are reported with it. Then, for accuracy only, each look is
rendered again with other seeds (``--spread-seeds``, 60 frames each; the string's pluck point and
amplitude, 2-9 cm either way, the background, the clutter, the coil's phase, the noise differ) and the spread of ``piml``'s axis RMS is reported: its median and
its maximum, with the worst seed; and open coils of other pitches and wires in the ``open_all`` look
are reported alongside (``--geometry-seeds``, no target). The two cores of the machine are shared
with other work; the load average is recorded with the results.

Run: ``.venv/bin/python benchmarks/vision.py`` (``--frames 120 --repeats 2`` for a quick run). Writes
``benchmarks/results/vision.json`` and ``benchmarks/results/vision.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from piml_casadi import DataError
from piml_casadi.sim import StringConfig, simulate_string
from piml_casadi.vision import (
    DEFAULT_RED,
    Chord,
    ExtractConfig,
    FrameReader,
    RenderConfig,
    extract_video,
    field_profile,
    render_video,
)

RESULTS = Path(__file__).resolve().parent / "results"
LENGTH = 0.4191
FPS = 226.0
SIZE = (1280, 720)
NOISE = 6.0
OPEN = {"pitch_m": 0.0142, "wire_m": 0.0018}
EXTRAS = {"tilt_deg": 4.0, "clutter": True, "occluder": "pole", "occluder_span": (0.15, 0.85)}
LOOKS = ("closed", "open", "closed_all", "open_all")


def look_config(name: str, frames: int, seed: int = 1) -> RenderConfig:
    """The render configuration of a look; the pole crosses during 30 frames in the middle of the clip
    (of at most a third of a short clip)."""
    kw: dict = dict(OPEN) if name.startswith("open") else {}
    if name.endswith("_all"):
        span = min(30, frames // 3)
        start = max(0, frames // 2 - span // 2)
        kw.update(EXTRAS, occlude=(start, start + span))
    return RenderConfig(width=SIZE[0], height=SIZE[1], noise_sigma=NOISE, seed=seed, **kw)


def spread_string(seed: int, frames: int):
    """The string of one spread seed: plucked at 0.3-0.8 of its length to 2-9 cm either way."""
    rng = np.random.default_rng([seed, 0x5B])
    amplitude = float(rng.uniform(0.02, 0.09) * rng.choice([-1.0, 1.0]))
    pluck_at = float(rng.uniform(0.3, 0.8))
    cfg = StringConfig(n_points=20, fps=FPS, duration=(frames - 1) / FPS, amplitude=amplitude, pluck_at=pluck_at)
    return simulate_string(cfg).clean, {"amplitude_m": amplitude, "pluck_at": pluck_at}


def geometry_spread(seeds: int, frames: int, tmp: str) -> dict:
    """Accuracy of ``piml`` on open coils of other geometries in the ``open_all`` look (tilt, clutter,
    pole): per seed a pitch of 1.0-2.0 cm (0.7-1.4 coil diameters) and a wire of 1.2-2.5 mm, with the
    seed's string (:func:`spread_string`). Reported, not a target: the looks the targets are for have
    the one pitch and wire of ``open``."""
    per_seed = []
    for seed in range(seeds):
        fld, pluck = spread_string(seed, frames)
        rng = np.random.default_rng([seed, 0x6E])
        pitch, wire = float(rng.uniform(0.010, 0.020)), float(rng.uniform(0.0012, 0.0025))
        base = look_config("open_all", frames, seed=seed)
        cfg = RenderConfig(**{**{k: v for k, v in vars(base).items() if not k.startswith("_")},
                              "pitch_m": pitch, "wire_m": wire})
        video = Path(tmp) / f"geometry_{seed}.mp4"
        rr = render_video(fld, video, cfg)
        try:
            sc = score_piml(extract_video(video, ExtractConfig(length_m=LENGTH)), fld, rr.geometry, rr)
            row = {"rms_field_px": sc["rms_field_px"], "visible_masked": sc["visible_masked"],
                   "hidden_masked": sc["hidden_masked"]}
        except DataError as exc:  # reported as a failure of the look, not a crash of the benchmark
            row = {"rms_field_px": float("inf"), "visible_masked": 1.0, "hidden_masked": None, "error": str(exc)}
        video.unlink()
        per_seed.append({"seed": seed, "pitch_m": pitch, "wire_m": wire, **pluck, **row})
        print(f"  geometry seed {seed}: done", flush=True)
    rms = [r["rms_field_px"] for r in per_seed]
    return {"look": "open_all", "frames": frames, "seeds": per_seed, "rms_median_px": statistics.median(rms),
            "rms_max_px": max(rms), "worst_seed": per_seed[int(np.argmax(rms))]["seed"],
            "seeds_at_most_0.5px": sum(r <= 0.5 for r in rms)}


def seed_spread(looks: list[str], seeds: int, frames: int, tmp: str) -> dict:
    """Accuracy of ``piml`` over renders of other seeds of each look (the string's pluck and amplitude,
    background, clutter, coil phase, noise and pole differ): the axis RMS of each and its median and
    maximum, the masked fractions."""
    strings = [spread_string(seed, frames) for seed in range(seeds)]
    out = {}
    for name in looks:
        per_seed = []
        for seed in range(seeds):
            fld, pluck = strings[seed]
            video = Path(tmp) / f"spread_{name}_{seed}.mp4"
            rr = render_video(fld, video, look_config(name, frames, seed=seed))
            sc = score_piml(extract_video(video, ExtractConfig(length_m=LENGTH)), fld, rr.geometry, rr)
            per_seed.append({"seed": seed, **pluck, "rms_field_px": sc["rms_field_px"],
                             "visible_masked": sc["visible_masked"], "hidden_masked": sc["hidden_masked"]})
            video.unlink()
        rms = [r["rms_field_px"] for r in per_seed]
        hidden = [r["hidden_masked"] for r in per_seed if r["hidden_masked"] is not None]
        out[name] = {"frames": frames, "seeds": per_seed, "rms_median_px": statistics.median(rms),
                     "rms_max_px": max(rms), "worst_seed": per_seed[int(np.argmax(rms))]["seed"],
                     "seeds_at_most_0.5px": sum(r <= 0.5 for r in rms),
                     "visible_masked_max": max(r["visible_masked"] for r in per_seed),
                     "hidden_masked_min": min(hidden) if hidden else None}
        print(f"  {name}: {seeds} seeds done", flush=True)
    return out


def timed(fn, *args, **kwargs):
    """Call ``fn``; return its result, wall seconds and CPU seconds of this process (all threads)."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - w0, time.process_time() - c0


def decode_only(path: Path) -> int:
    """Plain sequential decoding; returns the frame count."""
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def _red_mask(frame: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    lo, hi = DEFAULT_RED.lower, DEFAULT_RED.upper
    a = cv2.inRange(hsv, (lo[0], lo[1], lo[2]), (179, hi[1], hi[2]))
    b = cv2.inRange(hsv, (0, lo[1], lo[2]), (hi[0], hi[1], hi[2]))
    return cv2.bitwise_or(a, b)


def paper_pipeline(path: Path, n_track: int = 100) -> tuple[np.ndarray, float]:
    """The paper-style extraction; returns tracked points (T, n_track, 2) and frames per second."""
    from skimage.morphology import skeletonize

    k5 = np.ones((5, 5), np.uint8)
    t0 = time.perf_counter()
    out = []
    pts = None
    with FrameReader(path) as reader:
        for frame in reader:
            mask = _red_mask(frame)
            mask = cv2.erode(cv2.dilate(mask, k5, iterations=2), k5, iterations=2)
            skel = skeletonize(mask > 0)
            ys, xs = np.nonzero(skel)
            sk = np.stack([xs, ys], axis=1).astype(float)
            if pts is None:
                order = np.argsort(sk[:, 0], kind="stable")
                pts = sk[order][np.linspace(0, len(sk) - 1, n_track).round().astype(int)]
            else:
                _, idx = cKDTree(sk).query(pts)
                pts = sk[idx]
            out.append(pts.copy())
    return np.array(out), len(out) / (time.perf_counter() - t0)


def visible_frames(rr) -> np.ndarray:
    """Frames in which the occluder hides no position."""
    return ~rr.occluded.any(axis=1)


def score_paper(points: np.ndarray, fld, geom, frames: np.ndarray) -> dict[str, float]:
    chord = Chord(*geom.ends_px)
    u, v = chord.to_chord(points[:, ::5])  # every 5th tracked point, as the paper's 20 positions
    # Field error: position j is where point j started (the paper's convention).
    z0 = np.clip(u[0], 0.0, chord.length)
    truth_fixed = field_profile(fld, z0 / geom.px_per_m) * geom.px_per_m
    inner = (z0 > 0.02 * chord.length) & (z0 < 0.98 * chord.length)
    field_err = (v - truth_fixed)[frames][:, inner]
    # Curve error: each point against the true curve at its own position along the chord.
    T = points.shape[0]
    zc = np.clip(u, 0.0, chord.length) / geom.px_per_m
    truth_own = np.stack([field_profile(fld.select_frames(i, i + 1), zc[i])[0] for i in range(T)]) * geom.px_per_m
    curve_err = (v - truth_own)[frames][:, inner]
    dup = float(np.mean([len(np.unique(p, axis=0)) < len(p) for p in points]))
    return {
        "rms_field_px": float(np.sqrt(np.mean(field_err**2))),
        "rms_curve_px": float(np.sqrt(np.mean(curve_err**2))),
        "frames_with_duplicates": dup,
    }


def score_piml(res, fld, geom, rr) -> dict[str, float]:
    truth = field_profile(fld, res.field.z) * geom.px_per_m
    err = res.field.s * geom.px_per_m - truth
    m = res.field.mask.copy()
    m[:, [0, -1]] = False  # the end positions lie on the chord by construction
    m[~visible_frames(rr)] = False
    rms = float(np.sqrt(np.mean(err[m] ** 2)))
    hidden = rr.occluded
    return {"rms_field_px": rms, "rms_curve_px": rms, "masked_fraction": res.masked_fraction,
            "visible_masked": float(1.0 - res.field.mask[~hidden].mean()),
            "hidden_masked": float(1.0 - res.field.mask[hidden].mean()) if hidden.any() else None,
            "max_abs_px": float(np.max(np.abs(err[m]))),
            "diameter_px": res.diameter_px, "turn_spacing_px": res.turn_spacing_px}


def figure(path: Path, video: Path, fld, geom, res, paper_pts: np.ndarray, frame_index: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cap = cv2.VideoCapture(str(video))
    cap.set(cv2.CAP_PROP_POS_FRAMES, frame_index)
    ok, frame = cap.read()
    cap.release()
    if not ok:
        return
    chord = Chord(*geom.ends_px)
    u = np.linspace(0, chord.length, 800)
    truth = chord.to_image(u, field_profile(fld, u / geom.px_per_m)[frame_index] * geom.px_per_m)
    ours = res.points_px[frame_index]
    theirs = paper_pts[frame_index]
    fig, axes = plt.subplots(1, 2, figsize=(14, 4.6), gridspec_kw={"width_ratios": [1.6, 1]})
    rgb = frame[:, :, ::-1]
    for ax, zoom in zip(axes, (False, True)):
        ax.imshow(rgb, interpolation="nearest")
        ax.plot(truth[:, 0], truth[:, 1], "-", color="white", lw=0.8, label="truth")
        ax.plot(ours[:, 0], ours[:, 1], "o", mfc="none", mec="lime", ms=7, mew=1.4, label="piml_casadi (sub-pixel)")
        ax.plot(theirs[:, 0], theirs[:, 1], "x", color="yellow", ms=4, mew=1.0, label="paper-style (skeleton, NN)")
        if zoom:
            s = np.abs(np.nan_to_num(res.field.s[frame_index]))
            j = int(np.argmax(s[1:-1])) + 1  # the interior position deflected most
            cx, cy = ours[j]
            ax.set_xlim(cx - 45, cx + 45)
            ax.set_ylim(cy + 28, cy - 28)
            ax.set_title("zoom: one position (pixel grid visible)")
        else:
            ax.set_title(f"frame {frame_index}: extracted axis over the rendered frame")
            ax.legend(loc="upper center", fontsize=8, framealpha=0.8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames per video (default 300)")
    ap.add_argument("--repeats", type=int, default=3, help="timing repeats, median reported (default 3)")
    ap.add_argument("--looks", default=",".join(LOOKS), help=f"comma-separated looks (default {','.join(LOOKS)})")
    ap.add_argument("--spread-seeds", type=int, default=12,
                    help="render seeds per look for the accuracy spread, 0 for none (default 12)")
    ap.add_argument("--spread-frames", type=int, default=60, help="frames per spread video (default 60)")
    ap.add_argument("--geometry-seeds", type=int, default=8,
                    help="open coils of other pitches and wires, reported (default 8; 0 for none)")
    args = ap.parse_args()
    looks = [v for v in str(args.looks).split(",") if v]
    unknown = sorted(set(looks) - set(LOOKS))
    if unknown:
        raise SystemExit(f"unknown look(s) {unknown}; choose from {list(LOOKS)}")
    RESULTS.mkdir(parents=True, exist_ok=True)
    fld = simulate_string(StringConfig(n_points=20, fps=FPS, duration=(args.frames - 1) / FPS, seed=0)).clean
    load_before = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory(prefix="piml-vision-bench-") as tmp:
        for name in looks:
            video = Path(tmp) / f"spring_{name}.mp4"
            t0 = time.perf_counter()
            rr = render_video(fld, video, look_config(name, args.frames))
            render_s = time.perf_counter() - t0
            cfg = ExtractConfig(length_m=LENGTH)
            dec, ours, theirs, cpu = [], [], [], {"decode": [], "piml": [], "piml_work": [], "paper": []}
            res = paper_pts = None
            n = rr.n_frames
            for _ in range(args.repeats):  # interleaved, so that changing load hits all three alike
                _, wall, c = timed(decode_only, video)
                dec.append(n / wall)
                cpu["decode"].append(1e3 * c / n)
                res, _, c = timed(extract_video, video, cfg)
                ours.append(res.processing_fps)
                cpu["piml"].append(1e3 * c / n)
                cpu["piml_work"].append(res.cpu_ms_per_frame)
                (paper_pts, fps_p), _, c = timed(paper_pipeline, video)
                theirs.append(fps_p)
                cpu["paper"].append(1e3 * c / n)
            smooth = extract_video(video, ExtractConfig(length_m=LENGTH, smooth=True))
            row = {
                "look": name,
                "render": {k: v for k, v in vars(rr.config).items() if not k.startswith("_")},
                "size": f"{SIZE[0]}x{SIZE[1]}",
                "noise_sigma": NOISE,
                "video_bytes_per_frame": video.stat().st_size / rr.n_frames,
                "frames": rr.n_frames,
                "frames_scored": int(visible_frames(rr).sum()),
                "render_s": render_s,
                "decode_fps": statistics.median(dec),
                "piml_fps": statistics.median(ours),
                "paper_fps": statistics.median(theirs),
                "piml_fps_all": ours,
                "paper_fps_all": theirs,
                "decode_fps_all": dec,
                "cpu_ms_per_frame": {k: statistics.median(v) for k, v in cpu.items()},
                "piml": score_piml(res, fld, rr.geometry, rr),
                "piml_smoothed": score_piml(smooth, fld, rr.geometry, rr),
                "paper": score_paper(paper_pts, fld, rr.geometry, visible_frames(rr)),
                "px_per_m": rr.geometry.px_per_m,
                "diameter_px": rr.geometry.diameter_px,
            }
            row["speedup"] = row["piml_fps"] / row["paper_fps"]
            # What two idle cores would give: decoding in its thread on one, the rest of the work (the
            # calling thread's CPU time) on the other, each at its measured CPU cost per frame. An
            # estimate: the measured frame rates above are under the shared load.
            cpu_ms = row["cpu_ms_per_frame"]
            row["piml_fps_idle_estimate"] = 1e3 / max(cpu_ms["decode"], cpu_ms["piml_work"])
            row["paper_fps_idle_estimate"] = 1e3 / max(cpu_ms["decode"], cpu_ms["paper"] - cpu_ms["decode"])
            row["error_ratio_field"] = row["piml"]["rms_field_px"] / row["paper"]["rms_field_px"]
            row["error_ratio_curve"] = row["piml"]["rms_curve_px"] / row["paper"]["rms_curve_px"]
            rows.append(row)
            if name == looks[-1]:
                occ = rr.config.occlude
                frame = min(rr.n_frames - 1, (occ[0] + occ[1]) // 2 if occ else 40)
                figure(RESULTS / "vision.png", video, fld, rr.geometry, res, paper_pts, frame)
            print(f"  {name}: done", flush=True)
        spread = seed_spread(looks, args.spread_seeds, args.spread_frames, tmp) if args.spread_seeds > 0 else {}
        geometry = geometry_spread(args.geometry_seeds, args.spread_frames, tmp) if args.geometry_seeds > 0 else None
    load_after = os.getloadavg()
    targets = {}
    for r in rows:
        targets[f"{r['look']}: throughput >= 226 fps (measured under the shared load)"] = r["piml_fps"] >= 226.0
        targets[f"{r['look']}: throughput >= 226 fps (idle 2-core estimate)"] = r["piml_fps_idle_estimate"] >= 226.0
        targets[f"{r['look']}: RMS <= 1/5 paper-style (curve)"] = r["error_ratio_curve"] <= 0.2
        targets[f"{r['look']}: RMS <= 1/5 paper-style (field)"] = r["error_ratio_field"] <= 0.2
    for name, sp in spread.items():
        targets[f"{name}: axis RMS <= 0.5 px on each of {len(sp['seeds'])} seeds"] = sp["rms_max_px"] <= 0.5
        targets[f"{name}: visible masked <= 2 % on each seed"] = sp["visible_masked_max"] <= 0.02
        if sp["hidden_masked_min"] is not None:
            targets[f"{name}: hidden masked >= 95 % on each seed"] = sp["hidden_masked_min"] >= 0.95
    out = {
        "benchmark": "vision",
        "command": "benchmarks/vision.py " + " ".join(f"--{k} {v}" for k, v in vars(args).items()),
        "machine": {"cpus": os.cpu_count(), "load_avg_before": load_before, "load_avg_after": load_after,
                    "python": platform.python_version(), "opencv": cv2.__version__},
        "looks": looks,
        "rows": rows,
        "seed_spread": spread,
        "geometry_spread": geometry,
        "targets_met": targets,
    }
    tmp_json = RESULTS / "vision.json.tmp"
    tmp_json.write_text(json.dumps(out, indent=2, default=float))
    os.replace(tmp_json, RESULTS / "vision.json")
    hdr = (f"{'look':>11} {'frames':>6} {'decode':>7} {'piml':>6} {'paper':>6} {'speedup':>7} "
           f"{'cpu ms/f dec/work/paper':>24} {'idle est.':>9} | "
           f"{'piml rms':>8} {'smoothed':>8} {'paper field':>11} {'paper curve':>11} {'ratio':>6} "
           f"{'vis mask':>8} {'hid mask':>8}")
    print(f"frames/s (median of {args.repeats}, decoding included) and RMS error [px] against the true axis "
          f"over the frames without the pole; {SIZE[0]}x{SIZE[1]}, noise {NOISE:g}, mp4v; load average "
          f"{load_before[0]:.1f} -> {load_after[0]:.1f} on {os.cpu_count()} cores")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        c = r["cpu_ms_per_frame"]
        cpu_txt = f"{c['decode']:.2f}/{c['piml_work']:.2f}/{c['paper']:.1f}"
        hid = r["piml"]["hidden_masked"]
        print(f"{r['look']:>11} {r['frames']:>6} {r['decode_fps']:>7.0f} {r['piml_fps']:>6.0f} {r['paper_fps']:>6.1f} "
              f"{r['speedup']:>6.1f}x {cpu_txt:>24} {r['piml_fps_idle_estimate']:>9.0f} | "
              f"{r['piml']['rms_field_px']:>8.3f} {r['piml_smoothed']['rms_field_px']:>8.3f} "
              f"{r['paper']['rms_field_px']:>11.2f} {r['paper']['rms_curve_px']:>11.2f} "
              f"{r['error_ratio_curve']:>6.3f} {r['piml']['visible_masked']:>8.3f} "
              f"{'-' if hid is None else f'{hid:.3f}':>8}")
    if spread:
        print(f"axis RMS [px] over render seeds ({args.spread_frames} frames each): median / max (worst seed), "
              "largest visible masked, smallest hidden masked")
        for name, sp in spread.items():
            hid = sp["hidden_masked_min"]
            print(f"{name:>11} {len(sp['seeds']):>3} seeds  {sp['rms_median_px']:.3f} / {sp['rms_max_px']:.3f} "
                  f"(seed {sp['worst_seed']})  {sp['visible_masked_max']:.3f}  {'-' if hid is None else f'{hid:.3f}'}")
    if geometry is not None:
        print(f"open_all with other pitches (1.0-2.0 cm) and wires (1.2-2.5 mm), {len(geometry['seeds'])} seeds: "
              f"axis RMS median {geometry['rms_median_px']:.3f} / max {geometry['rms_max_px']:.3f} px "
              f"(seed {geometry['worst_seed']}), {geometry['seeds_at_most_0.5px']} at most 0.5 px")
    for k, v in targets.items():
        print(f"  target {k}: {'met' if v else 'NOT met'}")
    print(f"wrote {RESULTS / 'vision.json'} and {RESULTS / 'vision.png'}")


if __name__ == "__main__":
    main()
