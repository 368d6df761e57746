"""Camera to deflection field: extract a flexible obstacle's centreline from video, and a synthetic camera.

Public API
----------
extract_video, extract_frames, ExtractConfig, ExtractionResult, CentrelineTracker
    Segment the obstacle by colour, measure its axis with sub-pixel accuracy at N positions along the
    chord between its fixed ends, and return a :class:`~piml_casadi.DeflectionField`. A band (a
    closed-pitch coil, a cable) is measured by its centreline; an open-pitch coil by the axis its wire
    zig-zags about, at the turn spacing found in the data.
ColourRange, DEFAULT_RED
    Soft HSV colour ranges (the default is saturated red, hue through 0).
smooth_field, SmoothingResult
    Temporal Kalman/RTS smoothing per point with noise levels estimated by maximum likelihood.
render_video, render_frames, RenderConfig, RenderResult, SpringGeometry, field_profile, scene_geometry
    The synthetic camera: a field drawn as a shaded, anti-aliased coiled spring (closed or open pitch) on
    a textured or cluttered background, optionally behind an occluder (a sleeve or a passing pole), with
    sensor noise and lossy compression, and the truth: the axis and which positions are hidden.
probe_video, FrameReader, VideoWriter, VideoInfo, VIDEO_SUFFIXES
    Video input (threaded decoding) and atomic output through OpenCV, and the output suffixes it writes.
TruncatedVideoWarning
    Warned when fewer frames can be decoded than a video's container declares.
"""

from __future__ import annotations

from ._centreline import Chord as Chord
from ._extract import (
    ExtractConfig as ExtractConfig,
    ExtractionResult as ExtractionResult,
    extract_frames as extract_frames,
    extract_video as extract_video,
)
from ._render import (
    RenderConfig as RenderConfig,
    RenderResult as RenderResult,
    SpringGeometry as SpringGeometry,
    field_profile as field_profile,
    render_frames as render_frames,
    render_video as render_video,
    scene_geometry as scene_geometry,
)
from ._segment import DEFAULT_RED as DEFAULT_RED, ColourRange as ColourRange
from ._tracker import CentrelineTracker as CentrelineTracker
from ._smooth import SmoothingResult as SmoothingResult, smooth_field as smooth_field
from ._video import (
    VIDEO_SUFFIXES as VIDEO_SUFFIXES,
    FrameReader as FrameReader,
    TruncatedVideoWarning as TruncatedVideoWarning,
    VideoInfo as VideoInfo,
    VideoWriter as VideoWriter,
    probe_video as probe_video,
)

__all__ = [
    "CentrelineTracker",
    "Chord",
    "ColourRange",
    "DEFAULT_RED",
    "ExtractConfig",
    "ExtractionResult",
    "FrameReader",
    "RenderConfig",
    "RenderResult",
    "SmoothingResult",
    "SpringGeometry",
    "TruncatedVideoWarning",
    "VIDEO_SUFFIXES",
    "VideoInfo",
    "VideoWriter",
    "extract_frames",
    "extract_video",
    "field_profile",
    "probe_video",
    "render_frames",
    "render_video",
    "scene_geometry",
    "smooth_field",
]
