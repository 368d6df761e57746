"""Video input and output through OpenCV: probing, a threaded frame reader, and an atomic writer.

Decoding runs in a background thread that feeds a bounded queue; OpenCV releases the GIL while it
decodes, so on two cores decoding overlaps the per-frame work of the caller.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from .._errors import ConfigError, RecordingError
from .._io import atomic_path

__all__ = ["VideoInfo", "probe_video", "FrameReader", "VideoWriter", "FOURCC_BY_SUFFIX"]

#: Codec chosen by the output file's suffix (both are written and read back by the OpenCV wheels).
FOURCC_BY_SUFFIX = {".mp4": "mp4v", ".avi": "MJPG"}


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
        Frame count stored in the container (an estimate for some formats; the reader counts exactly).
    """

    path: Path
    width: int
    height: int
    fps: float
    n_frames: int


def _open(path: str | os.PathLike[str]) -> tuple[Path, cv2.VideoCapture]:
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"Video `{path}` does not exist or is not a file.")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise RecordingError(
            f"Cannot read video `{path}`: OpenCV could not open it (damaged, or not a video in a format this "
            "OpenCV build decodes; convert it to .mp4 or .avi)."
        )
    return path, cap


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
            n_frames=max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0),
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

    Notes
    -----
    Use as a context manager or iterate to the end; closing early stops the thread. Frames come in file
    order and each is a fresh array the consumer may keep.
    """

    def __init__(self, path: str | os.PathLike[str], *, queue_size: int = 16) -> None:
        self.path, cap = _open(path)
        self._cap = cap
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
                    break
                if not self._put(frame):
                    return
        except BaseException as exc:  # pragma: no cover - surfaced to the consumer
            self._error = exc
        finally:
            self._cap.release()
            self._put(_END)

    def __iter__(self) -> Iterator[np.ndarray]:
        while True:
            item = self._queue.get()
            if item is _END:
                if self._error is not None:  # pragma: no cover
                    raise RecordingError(f"Decoding `{self.path}` failed: {self._error}") from None
                return
            yield item  # type: ignore[misc]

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
