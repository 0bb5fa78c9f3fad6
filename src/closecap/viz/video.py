"""Streaming MP4 writer whose files play in browsers (H.264, yuv420p, faststart).

OpenCV's pip wheels encode only MPEG-4 part 2 (``mp4v``), which Chromium and
Firefox do not decode. With the ``render`` extra installed, ``imageio-ffmpeg``
ships an ffmpeg executable inside its wheel; :class:`VideoWriter` pipes raw BGR
frames into it and gets H.264 (``libx264``, ``yuv420p``, ``-movflags +faststart``
so playback starts before the whole file has loaded). The frames are converted to
``yuv420p`` (BT.601, limited range, as ffmpeg would) by OpenCV before they reach the
pipe: half the bytes to send, and OpenCV's conversion costs a fraction of ffmpeg's.
Without imageio-ffmpeg the writer falls back to OpenCV ``mp4v`` and logs a warning
once per file.

Frames go in one at a time (memory does not grow with the video's length). With
H.264, a thread of the writer feeds ffmpeg: :meth:`VideoWriter.write` queues a copy
of the frame, converted (at most ``queue_frames`` wait), and returns, so the caller draws the
next frame while ffmpeg encodes; an ffmpeg failure is raised by the next
:meth:`~VideoWriter.write` or by :meth:`~VideoWriter.close`. The video is written
to ``<name>.part.mp4`` beside the target and moved over the target by
:meth:`VideoWriter.close` (``os.replace``, atomic), so a reader never sees half a
file; a writer left by an exception removes its partial file.

Example::

    with VideoWriter("overlays/cam01.mp4", fps=30) as out:
        for frame in frames:          # (H, W, 3) uint8, BGR
            out.write(frame)
    # out.backend == "ffmpeg-h264" (or "opencv-mp4v")
"""

from __future__ import annotations

import logging
import os
import queue
import threading
from pathlib import Path

import cv2
import numpy as np

from closecap.errors import CloseCapError, InputError, MissingExtraError

log = logging.getLogger(__name__)

H264, MP4V = "ffmpeg-h264", "opencv-mp4v"


def ffmpeg_executable() -> str | None:
    """Path of imageio-ffmpeg's bundled ffmpeg, or None when the package is not installed."""
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    try:
        return imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError:  # installed without a usable binary for this platform
        return None


def even_size(frame: np.ndarray) -> np.ndarray:
    """(H, W, 3) -> (H', W', 3) with H', W' even, repeating the last row/column.

    yuv420p subsamples chroma 2x2, so libx264 refuses odd sizes; padding keeps every
    source pixel (a crop would drop one) and leaves the picture where it was.
    """
    h, w = frame.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return frame
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


class VideoWriter:
    """Write BGR frames to an MP4 file, atomically renamed into place at :meth:`close`.

    path: target ``.mp4``; fps: frames per second; backend: "auto" (H.264 when
    imageio-ffmpeg is installed, else mp4v), "ffmpeg-h264" (raises
    :class:`~closecap.errors.MissingExtraError` without it) or "opencv-mp4v";
    crf: H.264 quality (18 near-lossless, 23 default, 28 small); preset: x264 speed;
    queue_frames: H.264 frames waiting for the encoder thread before :meth:`write` blocks.
    Every frame must have the size of the first one ((H, W, 3) uint8, BGR).
    """

    def __init__(
        self,
        path: str | Path,
        fps: float,
        backend: str = "auto",
        crf: int = 23,
        preset: str = "veryfast",
        queue_frames: int = 4,
    ) -> None:
        if backend not in ("auto", H264, MP4V):
            raise ValueError(f"unknown video backend {backend!r}")
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.path = Path(path)
        self.part = self.path.with_name(self.path.name + ".part.mp4")
        self.fps = float(fps)
        self.crf, self.preset = int(crf), preset
        exe = ffmpeg_executable() if backend != MP4V else None
        if backend == H264 and exe is None:
            raise MissingExtraError("imageio-ffmpeg", "render")
        self.backend = H264 if exe is not None else MP4V
        self.size: tuple[int, int] | None = None  # (width, height) as written
        self.frames = 0
        self._cv = None
        self._closed = False
        self._queue_size = max(1, int(queue_frames))
        self._frames_in: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        self._error: tuple[str, BaseException] | None = None  # (when, what) of ffmpeg
        self._stop = False  # abort(): the thread drops the frames still queued

    # -- opening on the first frame (its size fixes the video's) --------------------------
    def _open(self, width: int, height: int) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise InputError(
                f"cannot create the folder ({err.strerror or err})",
                path=self.path.parent,
                fix="choose an output folder you can write to (--out)",
            ) from None
        self.size = (width, height)
        if self.backend == H264:
            self._frames_in = queue.Queue(self._queue_size)
            self._thread = threading.Thread(
                target=self._encode,
                args=(width, height),
                name=f"ffmpeg {self.path.name}",
                daemon=True,  # a writer never closed must not keep the process alive
            )
            self._thread.start()
        else:
            log.warning(
                "writing %s as MPEG-4 part 2 (mp4v), which browsers do not play; "
                "install imageio-ffmpeg (pip install 'closecap[render]') for H.264",
                self.path.name,
            )
            self._cv = cv2.VideoWriter(
                str(self.part), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (width, height)
            )
            if not self._cv.isOpened():
                raise CloseCapError(
                    "OpenCV could not open a video file for writing",
                    path=self.part,
                    fix="check the output folder is writable",
                )

    def _encode(self, width: int, height: int) -> None:
        """The encoder thread: runs ffmpeg and feeds it the queued frames until ``None``."""
        import imageio_ffmpeg  # optional extra (closecap[render]); checked in __init__

        assert self._frames_in is not None  # created with the thread
        when = "starting"  # then "writing", and "finishing" once the closing None is taken
        try:
            gen = imageio_ffmpeg.write_frames(
                str(self.part),
                (width, height),
                fps=self.fps,
                codec="libx264",
                pix_fmt_in="yuv420p",  # converted by write()
                pix_fmt_out="yuv420p",
                quality=None,
                bitrate=None,
                macro_block_size=1,
                ffmpeg_log_level="error",
                output_params=[
                    "-crf",
                    str(self.crf),
                    "-preset",
                    self.preset,
                    "-movflags",
                    "+faststart",
                ],
            )
            gen.send(None)  # starts ffmpeg
            when = "writing"
            while (frame := self._frames_in.get()) is not None:
                if not self._stop:
                    gen.send(frame)
            when = "finishing"
            gen.close()  # waits for ffmpeg to finish the file (moov atom first)
        except Exception as err:  # noqa: BLE001 - handed to the caller's thread
            self._error = (when, err)
            if when != "finishing":  # never leave write() blocked: take frames up to the None
                while self._frames_in.get() is not None:
                    pass

    def _raise_error(self) -> None:
        assert self._error is not None
        when, err = self._error
        if when == "finishing":
            raise CloseCapError(
                f"ffmpeg failed to finish the video: {err}",
                path=self.path,
                fix="check free disk space",
            ) from None
        raise CloseCapError(
            f"ffmpeg stopped while writing: {err}",
            path=self.path,
            fix="check free disk space in the output folder",
        ) from None

    def write(self, frame: np.ndarray) -> None:
        """Append one (H, W, 3) uint8 BGR frame (with H.264, queued for the encoder)."""
        if self._closed:
            raise ValueError("write() on a closed VideoWriter")
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"expected an (H, W, 3) uint8 frame, got {frame.shape} {frame.dtype}")
        if self.backend == H264:
            frame = even_size(frame)
        h, w = frame.shape[:2]
        if self.size is None:
            self._open(w, h)
        elif (w, h) != self.size:
            raise ValueError(f"frame size {w}x{h} differs from the video's {self.size}")
        if self._frames_in is not None:
            if self._error is not None:
                self.abort()
                self._raise_error()
            # a new array (the caller may reuse its frame): planar Y, then U, then V
            self._frames_in.put(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_BGR2YUV_I420))
        else:
            self._cv.write(frame)
        self.frames += 1

    def close(self) -> Path | None:
        """Finish the file and move it onto ``path``. Returns the path (None if no frames)."""
        if self._closed:
            return self.path if self.frames else None
        self._closed = True
        if self._join():
            self._remove_part()
            self.frames = 0
            self._raise_error()
        if self._cv is not None:
            self._cv.release()
            self._cv = None
        if not self.frames:
            self._remove_part()
            return None
        os.replace(self.part, self.path)
        return self.path

    def abort(self) -> None:
        """Stop writing and delete the partial file; ``path`` is left untouched."""
        self._closed = True
        self._stop = True
        self._join()
        self.frames = 0
        if self._cv is not None:
            self._cv.release()
            self._cv = None
        self._remove_part()

    def _join(self) -> bool:
        """End the encoder thread (ffmpeg finishes the file); True if ffmpeg failed."""
        if self._thread is not None:
            assert self._frames_in is not None  # created with the thread
            self._frames_in.put(None)
            self._thread.join()
            self._thread = self._frames_in = None
        return self._error is not None

    def _remove_part(self) -> None:
        try:
            self.part.unlink()
        except FileNotFoundError:
            pass

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
