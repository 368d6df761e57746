"""``piml-casadi import-points``: a tracked-points recording (``.mat``) to a deflection field (``.npz``)."""

from __future__ import annotations

import argparse

import numpy as np

from .._io import check_output
from ..recordings import DEFAULT_FPS, DEFAULT_LENGTH_M, import_points
from ._common import CommandResult, add_ends_option, add_json_flag, parse_frames

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``import-points`` subcommand to ``sub``."""
    p = sub.add_parser(
        "import-points",
        help="import a tracked-points recording (.mat) as a deflection field (.npz)",
        description=(
            "Read tracked centreline points (MATLAB arrays x = column, y = row, z = 0-based frame), "
            "resample each frame at N positions evenly spaced along the chord, measure the deflection "
            "perpendicular to the chord in metres (positive up) and write a deflection field. By default "
            "(--ends fit) the fixed ends are the clamps fitted to the motion, beyond the image, and the N "
            "positions span the part of the chord every usable frame's points cover; the field records the "
            "clamps as its span (z from the first clamp). With --ends recording or frame the N positions run "
            "from one tracked end to the other, both ends included and held at 0. "
            "Frames with too few distinct points are masked, never invented. With --json, "
            "masked_frames is the number of frames with at least one masked entry, length_m the observed "
            "extent z[-1] - z[0] and span_m the fixed ends."
        ),
    )
    p.add_argument("recording", metavar="REC.mat", help="tracked-points recording (.mat with x, y, z)")
    p.add_argument("-o", "--output", required=True, metavar="FIELD.npz", help="deflection field to write")
    p.add_argument(
        "--frames", metavar="A:B", default=None,
        help="half-open frame range in the recording's numbering (default: all), e.g. 102:301",
    )
    p.add_argument("--points", type=int, default=20, metavar="N",
                   help="positions along the chord, N >= 3 (default: 20)")
    p.add_argument("--fps", type=float, default=DEFAULT_FPS, help=f"frame rate [1/s] (default: {DEFAULT_FPS:g})")
    p.add_argument("--length-m", type=float, default=DEFAULT_LENGTH_M,
                   help=f"length between the fixed ends [m] (default: {DEFAULT_LENGTH_M:g})")
    add_ends_option(p)
    p.add_argument("--mask-repeated", action="store_true",
                   help="mask frames that repeat the previous frame's points exactly")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> CommandResult:
    """Import the recording and write the field; the output is checked before any work is done."""
    frames = parse_frames(args.frames)
    out = check_output(args.output, inputs=(args.recording,), suffixes=(".npz",))
    field = import_points(
        args.recording, frames=frames, n_points=args.points, fps=args.fps, length_m=args.length_m,
        ends=args.ends, mask_repeated=args.mask_repeated,
    )
    field.save(out)
    prov = field.meta["provenance"]
    frame_numbers = prov["frames"]
    masked_frames = int((~field.mask).any(axis=1).sum())
    max_abs = float(np.nanmax(np.abs(field.s))) if field.mask.any() else None
    data = {
        "output": str(out),
        "source": prov["path"],
        "frames": field.n_frames,
        "first_frame": frame_numbers[0],
        "last_frame": frame_numbers[-1],
        "points": field.n_points,
        "fps": field.fps,
        "duration_s": field.duration,
        "length_m": field.length,
        "span_m": list(field.span),
        "px_per_m": prov["px_per_m"],
        "ends_px": prov["ends_px"],
        "max_abs_deflection_m": max_abs,
        "masked_frames": masked_frames,
        "repeated_frames": len(prov["repeated_frames"]),
    }
    max_txt = "n/a" if max_abs is None else f"{max_abs * 1e3:.1f} mm"
    text = (
        f"wrote {out}: {field.n_frames} frames ({frame_numbers[0]}..{frame_numbers[-1]}) x {field.n_points} points, "
        f"{field.duration:.3f} s at {field.fps:g} fps, max |deflection| {max_txt}, "
        f"{masked_frames} frame(s) with masked entries, {len(prov['repeated_frames'])} repeated frame(s)"
    )
    return CommandResult(data=data, text=text, files=[str(out)])
