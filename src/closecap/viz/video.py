"""Streaming MP4 writer whose files play in browsers (H.264, yuv420p, faststart).

OpenCV's pip wheels encode only MPEG-4 part 2 (``mp4v``), which Chromium and
Firefox do not decode. With the ``render`` extra installed, ``imageio-ffmpeg``
ships an ffmpeg executable inside its wheel; :class:`VideoWriter` pipes raw BGR
frames into it and gets H.264 (``libx264``, ``yuv420p``, ``-movflags +faststart``
so playback starts before the whole file has loaded). Without it the writer falls
back to OpenCV ``mp4v`` and logs a warning once per file.

Frames go in one at a time (memory does not grow with the video's length). The
video is written to ``<name>.part.mp4`` beside the target and moved over the
target by :meth:`VideoWriter.close` (``os.replace``, atomic), so a reader never
sees half a file; a writer left by an exception removes its partial file.

Example::

    with VideoWriter("overlays/cam01.mp4", fps=30) as out:
        for frame in frames:          # (H, W, 3) uint8, BGR
            out.write(frame)
    # out.backend == "ffmpeg-h264" (or "opencv-mp4v")
"""

from __future__ import annotations

import logging
import os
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
    crf: H.264 quality (18 near-lossless, 23 default, 28 small); preset: x264 speed.
    Every frame must have the size of the first one ((H, W, 3) uint8, BGR).
    """

    def __init__(
        self,
        path: str | Path,
        fps: float,
        backend: str = "auto",
        crf: int = 23,
        preset: str = "veryfast",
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
        self._gen = None
        self._cv = None
        self._closed = False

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
            import imageio_ffmpeg

            self._gen = imageio_ffmpeg.write_frames(
                str(self.part),
                (width, height),
                fps=self.fps,
                codec="libx264",
                pix_fmt_in="bgr24",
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
            self._gen.send(None)  # starts ffmpeg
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

    def write(self, frame: np.ndarray) -> None:
        """Append one (H, W, 3) uint8 BGR frame."""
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
        if self._gen is not None:
            try:
                self._gen.send(np.ascontiguousarray(frame))
            except OSError as err:
                self.abort()
                raise CloseCapError(
                    f"ffmpeg stopped while writing: {err}",
                    path=self.path,
                    fix="check free disk space in the output folder",
                ) from None
        else:
            self._cv.write(frame)
        self.frames += 1

    def close(self) -> Path | None:
        """Finish the file and move it onto ``path``. Returns the path (None if no frames)."""
        if self._closed:
            return self.path if self.frames else None
        self._closed = True
        if self._gen is not None:
            try:
                self._gen.close()  # waits for ffmpeg to finish the file (moov atom first)
            except OSError as err:
                self._remove_part()
                raise CloseCapError(
                    f"ffmpeg failed to finish the video: {err}",
                    path=self.path,
                    fix="check free disk space",
                ) from None
            self._gen = None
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
        if self._gen is not None:
            try:
                self._gen.close()
            except OSError:
                pass
            self._gen = None
        if self._cv is not None:
            self._cv.release()
            self._cv = None
        self._remove_part()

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
