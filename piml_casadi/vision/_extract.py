"""From a camera recording to a deflection field: the extraction pipeline.

Per frame: sample a strip that follows the previous frame's centreline (predicted with its velocity),
score the obstacle's colour softly, take per-column centroids across the chord, check each column's
band extent against the obstacle's diameter (occluded or missing columns fail), and fit the centreline
at N positions evenly spaced along the chord (sub-pixel). When the track is lost (or at the start), the
whole region of interest is segmented (threshold, opening, large connected components) to acquire the
band again. The two fixed ends are found in the first good frames (median of per-frame sub-pixel
estimates) unless given, and held fixed.

The obstacle's scales come from the same first frames (:func:`~piml_casadi.vision._coil.coil_scale`).
An open-pitch coil shows as a wire zig-zagging about its axis with the spacing of the turns; then the
strip follows the axis and spans the coil, a column's extent is checked against the wire's thickness,
and at each position the axis is fitted through the zig-zag over two turns (a quadratic plus harmonics
of the turn spacing). A column counts as missing when the colour's extent in it is outside the expected
range (hidden behind something, cut, merged with another object of the colour); a position is masked
where the obstacle is not seen at it, and fitted from the side that is seen next to an occluder.

Decoding runs in a reader thread (OpenCV releases the GIL), and only the strip around the obstacle is
processed, so on two cores the pipeline runs at about the decoder's speed.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .._errors import ConfigError, DataError, RecordingError
from .._io import check_output
from .._validate import check_int, check_positive
from ..field import DeflectionField
from ._centreline import Chord
from ._ends import combine_ends, find_ends, median_scale, scale_along
from ._segment import DEFAULT_RED, ColourRange
from ._smooth import SmoothingResult, smooth_field
from ._tracker import CentrelineTracker
from ._video import VIDEO_SUFFIXES, FrameReader, VideoWriter, probe_video

__all__ = ["ExtractConfig", "ExtractionResult", "extract_video", "extract_frames"]


@dataclass(frozen=True, kw_only=True)
class ExtractConfig:
    """How to turn a recording into a deflection field.

    Parameters
    ----------
    n_points : int
        Positions along the chord, evenly spaced from one fixed end to the other (both included).
    length_m : float, optional
        Known distance between the fixed ends [m]; sets the scale. Give this or ``px_per_m``.
    px_per_m : float, optional
        Image scale [pixels per metre]. Give this or ``length_m``.
    ends : (x1, y1, x2, y2), optional
        The fixed ends in image coordinates [px]; default: found in the first good frames.
    colour : ColourRange
        HSV range of the obstacle (default: saturated red, hue through 0).
    roi : (x, y, w, h), optional
        Only this rectangle of the frame is searched.
    smooth : bool
        Smooth each point over time (Kalman/RTS, noise levels estimated by maximum likelihood).
    fps : float, optional
        Frame rate [1/s]; default: the one stored in the video.
    end_frames : int
        Good frames whose end estimates are combined (median).
    min_extent, max_extent : float
        A column is valid when the colour's extent in it (across the chord, corrected for its slope) is
        within these fractions of the typical extent: the band's diameter, or for an open coil the
        wire's thickness (outside: occluded, cut, or merged with something of the same colour). The
        lower one also chooses the columns the ends are located from.
    """

    n_points: int = 20
    length_m: float | None = None
    px_per_m: float | None = None
    ends: tuple[float, float, float, float] | None = None
    colour: ColourRange = DEFAULT_RED
    roi: tuple[int, int, int, int] | None = None
    smooth: bool = False
    fps: float | None = None
    end_frames: int = 3
    min_extent: float = 0.7
    max_extent: float = 1.35

    def __post_init__(self) -> None:
        check_int(self.n_points, "n_points", minimum=3)
        for name in ("length_m", "px_per_m", "fps"):
            if getattr(self, name) is not None:
                check_positive(getattr(self, name), name)
        if (self.length_m is None) == (self.px_per_m is None):
            raise ConfigError(
                "Give exactly one of `length_m` (the known distance between the fixed ends) and `px_per_m` "
                f"(the image scale); got length_m={self.length_m!r}, px_per_m={self.px_per_m!r}."
            )
        if self.ends is not None:
            e = tuple(float(v) for v in self.ends)
            if len(e) != 4 or not all(math.isfinite(v) for v in e):
                raise ConfigError(f"`ends` must be four finite numbers x1,y1,x2,y2; got {self.ends!r}.")
            if math.hypot(e[2] - e[0], e[3] - e[1]) < 8.0:
                raise ConfigError(f"`ends` {e} are less than 8 pixels apart; give the two fixed ends of the obstacle.")
            object.__setattr__(self, "ends", e)
        if self.roi is not None:
            r = tuple(self.roi)
            if len(r) != 4 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in r):
                raise ConfigError(f"`roi` must be four integers x,y,w,h; got {self.roi!r}.")
            if r[0] < 0 or r[1] < 0 or r[2] < 8 or r[3] < 8:
                raise ConfigError(f"`roi` {r} must have x, y >= 0 and a width and height of at least 8 pixels.")
            object.__setattr__(self, "roi", tuple(int(v) for v in r))
        if not isinstance(self.colour, ColourRange):
            raise ConfigError(f"`colour` must be a ColourRange; got {type(self.colour).__name__}.")
        check_int(self.end_frames, "end_frames", minimum=1)
        if not (0.0 < self.min_extent < 1.0 < self.max_extent):
            raise ConfigError(
                f"Need 0 < min_extent < 1 < max_extent; got {self.min_extent!r}, {self.max_extent!r}."
            )


@dataclass(frozen=True, kw_only=True)
class ExtractionResult:
    """What :func:`extract_video` measured.

    Attributes
    ----------
    field : DeflectionField
        Deflection [m] perpendicular to the chord, positive up, at ``n_points`` positions from end 1 to
        end 2; masked where the obstacle was not seen.
    ends_px : ndarray (2, 2)
        The fixed ends (full-frame image coordinates, pixels).
    px_per_m : float
        Image scale used.
    diameter_px : float
        The obstacle's apparent diameter [px] (for an open coil, of the envelope of its turns).
    turn_spacing_px : float or None
        Spacing of an open coil's turns along the chord [px]; None for a band (a closed coil, a cable).
    points_px : ndarray (T, N, 2)
        Image coordinates of the sample points (NaN where masked), for drawing.
    processing_fps : float
        Frames per second of the whole extraction, decoding included.
    cpu_ms_per_frame : float
        CPU time per frame of the calling thread, i.e. of all the work except decoding (which runs in
        its own thread) [ms]: what bounds the throughput when a core is free for the decoder.
    fps : float
        The recording's frame rate.
    frames_decoded : int
        Frames read and measured (the field's ``n_frames``).
    frames_expected : int or None
        Frames the source declares (a video container's count), None when unknown. More than
        ``frames_decoded`` means the file is cut or damaged: the field covers its first frames only.
    smoothing : SmoothingResult or None
        Noise estimates of the temporal smoother, when it ran.
    """

    field: DeflectionField
    ends_px: np.ndarray
    px_per_m: float
    diameter_px: float
    turn_spacing_px: float | None
    points_px: np.ndarray
    processing_fps: float
    cpu_ms_per_frame: float
    fps: float
    frames_decoded: int
    frames_expected: int | None = None
    smoothing: SmoothingResult | None = field(default=None, repr=False)

    @property
    def truncated(self) -> bool:
        """True when fewer frames were decoded than the source declares."""
        return self.frames_expected is not None and self.frames_decoded < self.frames_expected

    @property
    def masked_fraction(self) -> float:
        """Fraction of the (frame, position) entries that are masked."""
        return float(1.0 - self.field.mask.mean())


def _roi_bounds(roi: tuple[int, int, int, int] | None, width: int, height: int) -> tuple[int, int, int, int]:
    if roi is None:
        return 0, 0, width, height
    x, y, w, h = roi
    if x + w > width or y + h > height:
        raise ConfigError(
            f"The ROI (`roi`, `--roi`) {roi} lies (partly) outside the {width} x {height} frame; give "
            f"x + w <= {width} and "
            f"y + h <= {height}."
        )
    return x, y, w, h


def extract_frames(
    frames: Iterable[np.ndarray],
    config: ExtractConfig,
    *,
    fps: float,
    frame_size: tuple[int, int] | None = None,
    source: str = "frames",
    on_frame: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], None] | None = None,
    progress: bool = False,
    total: int | None = None,
) -> ExtractionResult:
    """Extract the deflection field from BGR frames (see :func:`extract_video` for a file).

    Parameters
    ----------
    frames : iterable of ndarray (H, W, 3) uint8
        The frames in order.
    config : ExtractConfig
        Options.
    fps : float
        Frame rate [1/s].
    frame_size : (width, height), optional
        Checked against the frames (and the ROI) when given.
    source : str
        Recorded in the field's metadata.
    on_frame : callable, optional
        Called as ``on_frame(frame, points_xy, valid, columns_xy)`` for each frame after measuring it
        (full-frame coordinates), for example to draw a preview.
    progress : bool
        Show a progress bar on stderr.
    total : int, optional
        Number of frames the source declares (a video container's count): sizes the progress bar and is
        recorded as ``frames_expected``.

    Returns
    -------
    ExtractionResult

    Raises
    ------
    RecordingError
        If there are no frames or their size changes.
    ConfigError
        If the ROI or the ends lie outside the frame.
    DataError
        If no frame shows the colour (check the HSV range) or the ends cannot be found.
    """
    if not isinstance(config, ExtractConfig):
        raise ConfigError(f"`config` must be an ExtractConfig; got {type(config).__name__}.")
    if fps is not None:
        check_positive(fps, "fps")
    t_start = time.perf_counter()
    cpu_start = time.thread_time()
    it = iter(frames)
    try:
        first = next(it)
    except StopIteration:
        if total:
            raise RecordingError(
                f"`{source}` declares {total} frames but none could be decoded; the file is damaged, copy or "
                "export the video again."
            ) from None
        raise RecordingError(f"`{source}` has no frames; nothing to extract.") from None
    if first.ndim != 3 or first.shape[2] != 3 or first.dtype != np.uint8:
        raise RecordingError(f"Frames must be BGR uint8 images (H, W, 3); got {first.shape} {first.dtype}.")
    height, width = first.shape[:2]
    if frame_size is not None and frame_size != (width, height):
        raise RecordingError(f"`{source}` frames are {width} x {height}, not {frame_size[0]} x {frame_size[1]}.")
    x0, y0, w, h = _roi_bounds(config.roi, width, height)
    offset = np.array([x0, y0], float)

    def crop(fr: np.ndarray) -> np.ndarray:
        if fr.shape[:2] != (height, width):
            raise RecordingError(f"`{source}`: frame size changed from {width} x {height} to {fr.shape[1]} x {fr.shape[0]}.")
        return fr if config.roi is None else fr[y0 : y0 + h, x0 : x0 + w]

    bar = tqdm(total=total, desc="extract", unit="frame", disable=not progress, leave=False)
    buffered: list[np.ndarray] = [first]
    colour = config.colour
    # ---- the fixed ends: given, or found in the first good frames
    if config.ends is not None:
        e = np.array(config.ends, float).reshape(2, 2)
        for p in e:
            if not (x0 <= p[0] <= x0 + w - 1 and y0 <= p[1] <= y0 + h - 1):
                raise ConfigError(
                    f"The end {tuple(p)} lies outside the frame or the ROI ({x0},{y0},{w},{h}); give ends inside it."
                )
        p1, p2 = e[0] - offset, e[1] - offset
        # End 1 is the left end (the top one for a chord closer to vertical), as when they are found.
        axis = 0 if abs(p2[0] - p1[0]) >= abs(p2[1] - p1[1]) else 1
        if p2[axis] < p1[axis]:
            p1, p2 = p2, p1
        chord = Chord(p1, p2)
        scales = [sc for sc in (scale_along(crop(fr), chord, colour) for fr in buffered) if sc is not None]
        while len(scales) < config.end_frames and len(buffered) < 120:
            try:
                fr = next(it)
            except StopIteration:
                break
            buffered.append(fr)
            sc = scale_along(crop(fr), chord, colour)
            if sc is not None:
                scales.append(sc)
        if not scales:
            raise DataError(
                f"No frame of `{source}` shows a band of the colour HSV {colour.lower}..{colour.upper} along the "
                "given ends; check `--hsv-lower/--hsv-upper`, `--ends` and `--roi`."
            )
        scale = median_scale(scales)
    else:
        estimates = []
        scanned = 0
        idx = 0
        while len(estimates) < config.end_frames:
            if idx < len(buffered):
                fr = buffered[idx]
            else:
                if scanned >= 240:
                    break
                try:
                    fr = next(it)
                except StopIteration:
                    break
                buffered.append(fr)
            idx += 1
            scanned += 1
            est = find_ends(crop(fr), colour, min_area=30, min_extent=config.min_extent)
            if est is not None:
                estimates.append(est)
        if not estimates:
            raise DataError(
                f"No obstacle of the colour HSV {colour.lower}..{colour.upper} was found in the first {scanned} "
                f"frame(s) of `{source}`; check `--hsv-lower/--hsv-upper` and `--roi`, or give `--ends`."
            )
        p1, p2, scale = combine_ends(estimates)
        chord = Chord(p1, p2)
    length_px = chord.length
    if config.length_m is not None:
        px_per_m = length_px / config.length_m
        length_m = float(config.length_m)
    else:
        px_per_m = float(config.px_per_m)  # type: ignore[arg-type]
        length_m = length_px / px_per_m
    tracker = CentrelineTracker(chord, scale.envelope, config.n_points, colour, config, scale=scale)
    diameter = scale.envelope

    rows_v: list[np.ndarray] = []
    rows_ok: list[np.ndarray] = []

    def handle(fr: np.ndarray) -> None:
        v, ok, cols = tracker.process(crop(fr))
        rows_v.append(v)
        rows_ok.append(ok)
        if on_frame is not None:
            pts = chord.to_image(tracker.u_samples, np.nan_to_num(v)) + offset
            on_frame(fr, pts, ok, cols + offset)
        bar.update(1)

    try:
        for fr in buffered:
            handle(fr)
        buffered.clear()
        for fr in it:
            handle(fr)
    finally:
        bar.close()
    elapsed = time.perf_counter() - t_start
    cpu = time.thread_time() - cpu_start
    V = np.array(rows_v)
    OK = np.array(rows_ok)
    if not OK.any():
        raise DataError(
            f"The obstacle was not measured in any frame of `{source}`; check the HSV range, the ROI and the ends."
        )
    T = V.shape[0]
    ends_full = np.stack([chord.p1 + offset, chord.p2 + offset])
    meta = {
        "fps": float(fps),
        "source": f"extract:{source}",
        "provenance": {
            "frames": list(range(T)),
            "frames_decoded": T,
            "frames_expected": total,
            "ends_px": ends_full.tolist(),
            "px_per_m": float(px_per_m),
            "length_m": float(length_m),
            "diameter_px": float(diameter),
            "turn_spacing_px": scale.period,
            "n_points": int(config.n_points),
            "hsv_lower": list(colour.lower),
            "hsv_upper": list(colour.upper),
            "roi": None if config.roi is None else list(config.roi),
            "ends_given": config.ends is not None,
            "deflection": "perpendicular to the chord from end 1 to end 2, positive up (to the left of end 1 -> end 2)",
        },
    }
    fld = DeflectionField(
        t=np.arange(T) / float(fps),
        z=tracker.u_samples / px_per_m,
        s=np.where(OK, V / px_per_m, np.nan),
        mask=OK,
        meta=meta,
    )
    smoothing = None
    if config.smooth:
        smoothing = smooth_field(fld)
        fld = smoothing.field
    pts = chord.to_image(tracker.u_samples[None, :], fld.s * px_per_m) + offset
    pts[~fld.mask] = np.nan
    return ExtractionResult(
        field=fld,
        ends_px=ends_full,
        px_per_m=float(px_per_m),
        diameter_px=float(diameter),
        turn_spacing_px=scale.period,
        points_px=pts,
        processing_fps=T / max(elapsed, 1e-9),
        cpu_ms_per_frame=1e3 * cpu / T,
        fps=float(fps),
        frames_decoded=T,
        frames_expected=total,
        smoothing=smoothing,
    )


def _draw_preview(frame: np.ndarray, pts: np.ndarray, ok: np.ndarray, cols: np.ndarray, thickness: int) -> np.ndarray:
    out = frame.copy()
    fin = np.all(np.isfinite(cols), axis=1)
    # Draw the valid stretches of the per-column centreline.
    idx = np.nonzero(fin)[0]
    if idx.size:
        breaks = np.nonzero(np.diff(idx) > 1)[0] + 1
        for seg in np.split(idx, breaks):
            if seg.size >= 2:
                poly = np.rint(cols[seg] * 16).astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(out, [poly], False, (255, 255, 0), thickness, cv2.LINE_AA, shift=4)
    r = max(2, 2 * thickness)
    for p, good in zip(pts, ok):
        c = (int(round(p[0] * 16)), int(round(p[1] * 16)))
        if good:
            cv2.circle(out, c, r * 16, (0, 255, 0), thickness, cv2.LINE_AA, shift=4)
        else:
            cv2.drawMarker(out, (int(round(p[0])), int(round(p[1]))), (0, 0, 255), cv2.MARKER_TILTED_CROSS, 3 * r, thickness)
    return out


def extract_video(
    path: str | os.PathLike[str],
    config: ExtractConfig,
    *,
    preview: str | os.PathLike[str] | None = None,
    progress: bool = False,
    queue_size: int = 16,
) -> ExtractionResult:
    """Extract the deflection field from a video file.

    Parameters
    ----------
    path : path-like
        The recording (any format this OpenCV build decodes, such as .mp4 or .avi).
    config : ExtractConfig
        Options (points, scale, ends, colour, ROI, smoothing).
    preview : path-like, optional
        Also write the video with the detected centreline (cyan) and sample points (green circles; red
        crosses where masked) drawn on it (``.mp4`` or ``.avi``), atomically.
    progress : bool
        Show a progress bar on stderr.
    queue_size : int
        Frames the reader thread decodes ahead.

    Returns
    -------
    ExtractionResult
        With ``frames_expected`` the container's frame count and ``frames_decoded`` the frames read.

    Raises
    ------
    RecordingError
        If the file is missing, unreadable or empty, or none of its frames can be decoded.
    ConfigError
        On inconsistent options (ROI outside the frame, unknown frame rate, a preview name without
        ``.mp4`` or ``.avi``, or one that is the input).
    DataError
        If the obstacle's colour is not found.

    Warns
    -----
    TruncatedVideoWarning
        When fewer frames could be decoded than the container declares (a cut or damaged file); the
        result then covers the frames before the damage.

    Notes
    -----
    Nothing is written unless the whole extraction succeeds.
    """
    if not isinstance(config, ExtractConfig):
        raise ConfigError(f"`config` must be an ExtractConfig; got {type(config).__name__}.")
    info = probe_video(path)
    fps = config.fps if config.fps is not None else info.fps
    if not (fps and math.isfinite(fps) and fps > 0):
        raise ConfigError(f"Video `{path}` does not state its frame rate; give it with `fps` (`--fps`).")
    _roi_bounds(config.roi, info.width, info.height)
    if preview is not None:
        check_output(preview, inputs=(path,), suffixes=VIDEO_SUFFIXES, option="preview")
    writer = None
    on_frame = None
    if preview is not None:
        writer = VideoWriter(preview, fps=float(fps), size=(info.width, info.height))
        thick = max(1, int(round(info.width / 640)))

        def on_frame(fr: np.ndarray, pts: np.ndarray, ok: np.ndarray, cols: np.ndarray) -> None:
            writer.write(_draw_preview(fr, pts, ok, cols, thick))

    try:
        with FrameReader(path, queue_size=queue_size) as reader:
            result = extract_frames(
                reader,
                config,
                fps=float(fps),
                frame_size=(info.width, info.height),
                source=Path(path).name,
                on_frame=on_frame,
                progress=progress,
                total=reader.frames_expected,
            )
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    if writer is not None:
        writer.close()
    return result
