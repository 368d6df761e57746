"""Video input and output through OpenCV: probing, a threaded frame reader, and an atomic writer.

Decoding runs in a background thread that feeds a bounded queue; OpenCV releases the GIL while it
decodes, so on two cores decoding overlaps the per-frame work of the caller.

A damaged file makes FFmpeg and OpenCV log on stderr, ahead of the package's own one-line error.
OpenCV's own log is silenced while this module opens or decodes a video; FFmpeg's can only be set
once per process, before its first video, so it is silenced from then on (a level the user set in
``OPENCV_FFMPEG_LOGLEVEL`` or ``OPENCV_FFMPEG_DEBUG`` is kept). A reader that decodes fewer frames
than the container declares warns with :class:`TruncatedVideoWarning`.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from .._errors import ConfigError, RecordingError
from .._io import atomic_path

__all__ = [
    "VideoInfo", "probe_video", "FrameReader", "VideoWriter", "FOURCC_BY_SUFFIX", "VIDEO_SUFFIXES",
    "TruncatedVideoWarning",
]

#: Codec chosen by the output file's suffix (both are written and read back by the OpenCV wheels).
FOURCC_BY_SUFFIX = {".mp4": "mp4v", ".avi": "MJPG"}
#: Output video suffixes, as :func:`~piml_casadi._io.check_output` takes them.
VIDEO_SUFFIXES = tuple(FOURCC_BY_SUFFIX)


class TruncatedVideoWarning(UserWarning):
    """Fewer frames could be decoded than the video's container declares (a cut or damaged file).

    The frames that were decoded are valid; the ones after the damage are missing.
    """


_quiet_lock = threading.Lock()
_quiet_depth = 0
_saved_log_level = 0


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence FFmpeg's and OpenCV's own logging on stderr while a video is opened or decoded.

    OpenCV's FFmpeg backend reads ``OPENCV_FFMPEG_LOGLEVEL`` once, when the process first opens a video
    or starts a writer, and the FFmpeg level it then sets holds for the whole process; changing the
    variable later has no effect, and ``cv2.utils.logging`` does not reach FFmpeg. So the variable is
    set (quiet, -8) the first time this module is about to open a file and stays set. OpenCV's own
    log level is global too: it is lowered while any reader or open is in progress (counted, since
    readers overlap) and restored after the last.
    """
    global _quiet_depth, _saved_log_level
    if "OPENCV_FFMPEG_LOGLEVEL" not in os.environ and "OPENCV_FFMPEG_DEBUG" not in os.environ:
        os.environ["OPENCV_FFMPEG_LOGLEVEL"] = "-8"  # AV_LOG_QUIET
    with _quiet_lock:
        if _quiet_depth == 0:
            _saved_log_level = cv2.utils.logging.getLogLevel()
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        _quiet_depth += 1
    try:
        yield
    finally:
        with _quiet_lock:
            _quiet_depth -= 1
            if _quiet_depth == 0:
                cv2.utils.logging.setLogLevel(_saved_log_level)


@dataclass(frozen=True, kw_only=True)
class VideoInfo:
    """What a video file says about itself.

    Attributes
    ----------
    path : Path
        The file.
    width, height : int
        Frame size in pixels.
    fps : float
        Frame rate stored in the file [1/s] (0 when the file does not say).
    n_frames : int
        Frame count stored in the container, 0 when it does not say (an estimate for some formats; the
        reader counts exactly).
    """

    path: Path
    width: int
    height: int
    fps: float
    n_frames: int


# Files are read with FFmpeg alone when the build has it. With any backend allowed, a file FFmpeg
# rejects as damaged is handed on to OpenCV's own AVI reader, which prints its complaints straight to
# stderr (no log level reaches it) and fails as well; FFmpeg reads .mp4, .avi and the usual camera
# formats itself.
_READ_BACKEND = cv2.CAP_FFMPEG if cv2.videoio_registry.hasBackend(cv2.CAP_FFMPEG) else cv2.CAP_ANY


def _open(path: str | os.PathLike[str]) -> tuple[Path, cv2.VideoCapture]:
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"Video `{path}` does not exist or is not a file.")
    with _quiet():
        cap = cv2.VideoCapture(str(path), _READ_BACKEND)
    if not cap.isOpened():
        cap.release()
        raise RecordingError(
            f"Cannot read video `{path}`: OpenCV could not open it (damaged, or not a video in a format this "
            "OpenCV build decodes; convert it to .mp4 or .avi)."
        )
    return path, cap


def _frame_count(cap: cv2.VideoCapture) -> int:
    """The frame count the container declares, 0 when it does not say (OpenCV then gives -1 or garbage)."""
    n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
    return int(n) if np.isfinite(n) and n > 0 else 0


def probe_video(path: str | os.PathLike[str]) -> VideoInfo:
    """Read a video's size, frame rate and frame count without decoding it.

    Raises
    ------
    RecordingError
        If the file does not exist or OpenCV cannot open it.
    """
    path, cap = _open(path)
    try:
        info = VideoInfo(
            path=path,
            width=int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            height=int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            fps=float(cap.get(cv2.CAP_PROP_FPS) or 0.0),
            n_frames=_frame_count(cap),
        )
    finally:
        cap.release()
    if info.width <= 0 or info.height <= 0:
        raise RecordingError(f"Cannot read video `{path}`: it reports no frame size (not a video?).")
    return info


_END = object()


class FrameReader:
    """Iterate over a video's BGR frames, decoded in a background thread.

    Parameters
    ----------
    path : path-like
        The video file.
    queue_size : int
        Frames decoded ahead of the consumer (bounded, so memory stays small).

    Attributes
    ----------
    frames_expected : int or None
        Frame count the container declares (None when it does not say).
    frames_decoded : int
        Frames decoded so far; final once iteration has ended.

    Warns
    -----
    TruncatedVideoWarning
        At the end of the iteration, when fewer frames were decoded than the container declares.

    Notes
    -----
    Use as a context manager or iterate to the end; closing early stops the thread. Frames come in file
    order and each is a fresh array the consumer may keep. FFmpeg and OpenCV stay silent on stderr
    while the reader runs (decoding errors in a damaged file included).
    """

    def __init__(self, path: str | os.PathLike[str], *, queue_size: int = 16) -> None:
        # Quiet from the open to the end of decoding, which the thread finishes by leaving this context.
        self._quiet_ctx = _quiet()
        self._quiet_ctx.__enter__()
        try:
            self.path, cap = _open(path)
        except BaseException:
            self._quiet_ctx.__exit__(None, None, None)
            raise
        self._cap = cap
        self.frames_expected: int | None = _frame_count(cap) or None
        self.frames_decoded = 0
        self._eof = False  # decoding reached the end of what the file holds (not stopped by close)
        self._queue: queue.Queue[object] = queue.Queue(maxsize=max(1, int(queue_size)))
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="piml-frame-reader", daemon=True)
        self._thread.start()

    def _put(self, item: object) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                ok, frame = self._cap.read()
                if not ok:
                    self._eof = True
                    break
                self.frames_decoded += 1
                if not self._put(frame):
                    return
        except BaseException as exc:  # pragma: no cover - surfaced to the consumer
            self._error = exc
        finally:
            self._cap.release()
            self._quiet_ctx.__exit__(None, None, None)
            self._put(_END)

    def __iter__(self) -> Iterator[np.ndarray]:
        while True:
            item = self._queue.get()
            if item is _END:
                if self._error is not None:  # pragma: no cover
                    raise RecordingError(f"Decoding `{self.path}` failed: {self._error}") from None
                if self.truncated:
                    warnings.warn(TruncatedVideoWarning(
                        f"Only {self.frames_decoded} of the {self.frames_expected} frames `{self.path.name}` "
                        f"declares could be decoded (the file is cut or damaged), so the result covers its "
                        f"first {self.frames_decoded} frames; copy or export the video again to get them all."
                    ), stacklevel=2)
                return
            yield item  # type: ignore[misc]

    @property
    def truncated(self) -> bool:
        """True once decoding has ended short of the frame count the container declares."""
        return self._eof and self.frames_expected is not None and self.frames_decoded < self.frames_expected

    def close(self) -> None:
        """Stop the decoding thread and release the file."""
        self._stop.set()
        self._thread.join(timeout=5.0)

    def __enter__(self) -> FrameReader:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def fourcc_for(path: str | os.PathLike[str]) -> str:
    """The codec used for an output file, from its suffix.

    Raises
    ------
    ConfigError
        If the suffix is not one this package writes.
    """
    suffix = Path(path).suffix.lower()
    if suffix not in FOURCC_BY_SUFFIX:
        raise ConfigError(
            f"Cannot write video `{path}`: use a `.mp4` (mp4v) or `.avi` (MJPG) file name; got suffix {suffix!r}."
        )
    return FOURCC_BY_SUFFIX[suffix]


class VideoWriter:
    """Write BGR frames to a video file atomically (temporary file, renamed on :meth:`close`).

    Parameters
    ----------
    path : path-like
        Output file; ``.mp4`` is written with the mp4v codec, ``.avi`` with MJPG.
    fps : float
        Frame rate stored in the file.
    size : (width, height)
        Frame size in pixels.

    Notes
    -----
    Use as a context manager: on an exception the temporary file is deleted and ``path`` is untouched.
    """

    def __init__(self, path: str | os.PathLike[str], *, fps: float, size: tuple[int, int]) -> None:
        fourcc = fourcc_for(path)
        if not (np.isfinite(fps) and fps > 0):
            raise ConfigError(f"Cannot write video `{path}`: the frame rate must be positive; got {fps!r}.")
        self.path = Path(path)
        self.size = (int(size[0]), int(size[1]))
        self._ctx = atomic_path(self.path)
        tmp = self._ctx.__enter__()
        with _quiet():
            self._writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), float(fps), self.size)
        if not self._writer.isOpened():
            self._writer.release()
            self._ctx.__exit__(RuntimeError, RuntimeError("writer"), None)
            raise ConfigError(f"OpenCV cannot write `{path}` with codec {fourcc} at size {self.size}.")
        self.n_written = 0

    def write(self, frame: np.ndarray) -> None:
        """Append one BGR uint8 frame of the writer's size."""
        if frame.shape[:2] != (self.size[1], self.size[0]):
            raise ConfigError(f"Frame of shape {frame.shape} does not match the video size {self.size}.")
        self._writer.write(frame)
        self.n_written += 1

    def close(self) -> None:
        """Finish the file and move it into place."""
        self._writer.release()
        self._ctx.__exit__(None, None, None)

    def abort(self) -> None:
        """Drop the file: nothing is written to ``path``."""
        self._writer.release()
        self._ctx.__exit__(RuntimeError, RuntimeError("aborted"), None)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
