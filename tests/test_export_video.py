"""closecap.viz.video: streamed MP4 files that OpenCV reads back and browsers play."""

from __future__ import annotations

import logging
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from closecap.errors import CloseCapError
from closecap.viz.video import H264, MP4V, VideoWriter, even_size, ffmpeg_executable

needs_ffmpeg = pytest.mark.skipif(
    ffmpeg_executable() is None, reason="imageio-ffmpeg not installed (render extra)"
)


def _frames(n=12, h=121, w=161):
    """A red bar growing left to right over a grey background, BGR uint8."""
    out = []
    for i in range(n):
        f = np.full((h, w, 3), 60, np.uint8)
        f[:, : (i + 1) * w // n] = (0, 0, 230)
        out.append(f)
    return out


def _read(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    info = (
        int(cap.get(cv2.CAP_PROP_FRAME_COUNT)),
        int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
        int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        cap.get(cv2.CAP_PROP_FPS),
    )
    cap.release()
    return frames, info


def test_even_size_pads_by_repeating_the_edge():
    f = np.arange(3 * 5 * 3, dtype=np.uint8).reshape(3, 5, 3)
    g = even_size(f)
    assert g.shape == (4, 6, 3)
    np.testing.assert_array_equal(g[:3, :5], f)
    np.testing.assert_array_equal(g[3, :5], f[2])
    np.testing.assert_array_equal(g[:3, 5], f[:, 4])
    assert even_size(g) is g


@needs_ffmpeg
def test_h264_video_reads_back_with_opencv(tmp_path):
    path = tmp_path / "sub" / "cam01.mp4"
    src = _frames()
    with VideoWriter(path, fps=25) as w:
        assert w.backend == H264
        for f in src:
            w.write(f)
    assert path.exists() and not w.part.exists()
    assert list(path.parent.iterdir()) == [path]
    frames, (count, width, height, fps) = _read(path)
    assert (count, width, height) == (12, 162, 122) and len(frames) == 12
    assert fps == pytest.approx(25.0)
    # content survives the encoder: the bar's right edge moves as written (+-2 px)
    for i in (0, 5, 11):
        red = frames[i][60, :161, 2] > 150
        edge = int(np.flatnonzero(red).max()) + 1
        assert abs(edge - (i + 1) * 161 // 12) <= 2
        assert np.abs(frames[i][:121, :161].astype(int) - src[i]).mean() < 4
    data = path.read_bytes()
    assert data.find(b"avc1") > 0  # H.264 sample entry
    assert 0 < data.find(b"moov") < data.find(b"mdat")  # faststart: index before the media


@needs_ffmpeg
@pytest.mark.parametrize("preset", ["ultrafast", "veryfast"])
def test_colours_survive_the_conversion_to_yuv420p(tmp_path, preset):
    # write() converts BGR to yuv420p itself (BT.601, limited range, U before V): each
    # colour decodes back as written, whatever the preset
    colours = [(230, 20, 20), (20, 230, 20), (20, 20, 230), (0, 0, 0), (255, 255, 255)]
    f = np.zeros((64, 16 * len(colours), 3), np.uint8)
    for k, c in enumerate(colours):
        f[:, 16 * k : 16 * (k + 1)] = c
    path = tmp_path / "colours.mp4"
    with VideoWriter(path, fps=10, preset=preset) as w:
        for _ in range(3):
            w.write(f)
    frames, (count, width, height, _) = _read(path)
    assert (count, width, height) == (3, 80, 64)
    for k, c in enumerate(colours):
        got = frames[-1][20:44, 16 * k + 4 : 16 * k + 12].reshape(-1, 3).mean(0)
        np.testing.assert_allclose(got, c, atol=8, err_msg=f"colour {c}")


def test_mp4v_fallback_warns_and_writes(tmp_path, caplog):
    path = tmp_path / "cam.mp4"
    with caplog.at_level(logging.WARNING, logger="closecap.viz.video"):
        with VideoWriter(path, fps=10, backend=MP4V) as w:
            for f in _frames(5, 120, 160):
                w.write(f)
    assert "browsers do not play" in caplog.text
    frames, (count, width, height, _) = _read(path)
    assert (count, width, height, len(frames)) == (5, 160, 120, 5)


@pytest.mark.parametrize("backend", [pytest.param(H264, marks=needs_ffmpeg), MP4V])
def test_failure_leaves_no_partial_file(tmp_path, backend):
    path = tmp_path / "v.mp4"
    with pytest.raises(RuntimeError):
        with VideoWriter(path, fps=10, backend=backend) as w:
            w.write(_frames(2, 64, 64)[0])
            raise RuntimeError("render failed")
    assert list(tmp_path.iterdir()) == []
    with VideoWriter(path, fps=10, backend=backend) as w:  # no frames: no file
        pass
    assert w.close() is None and list(tmp_path.iterdir()) == []


def test_bad_frames_are_refused(tmp_path):
    w = VideoWriter(tmp_path / "v.mp4", fps=10, backend=MP4V)
    w.write(np.zeros((64, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="differs"):
        w.write(np.zeros((64, 80, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        w.write(np.zeros((64, 64, 3), np.float32))
    w.abort()
    with pytest.raises(ValueError):
        VideoWriter(tmp_path / "x.mp4", fps=0)


@needs_ffmpeg
def test_encoder_thread_keeps_each_frame_as_written(tmp_path):
    # write() returns before ffmpeg has the frame: the caller may draw the next frame into
    # the same array, the video still has each frame as it was when written
    path = tmp_path / "reuse.mp4"
    buf = np.zeros((120, 160, 3), np.uint8)
    with VideoWriter(path, fps=10, queue_frames=8) as w:
        for i in range(10):
            buf[:] = 25 * i
            w.write(buf)
    frames, (count, *_) = _read(path)
    assert count == 10
    for i, f in enumerate(frames):
        assert abs(float(f.mean()) - 25 * i) < 8, (i, f.mean())  # yuv420p rounding


@needs_ffmpeg
@pytest.mark.parametrize("fails_at", ["frame", "end"])
def test_ffmpeg_failure_is_one_error_and_no_file(tmp_path, monkeypatch, fails_at):
    import imageio_ffmpeg

    def broken(path, *args, **kwargs):  # ffmpeg dies at the 3rd frame (disk full) or at the end
        open(path, "wb").close()
        n = 0
        try:
            while True:
                yield
                n += 1
                if fails_at == "frame" and n == 3:
                    raise OSError(32, "Broken pipe")
        finally:
            if fails_at == "end":
                raise OSError(28, "No space left on device")

    monkeypatch.setattr(imageio_ffmpeg, "write_frames", broken)
    path = tmp_path / "v.mp4"
    w = VideoWriter(path, fps=10)
    with pytest.raises(CloseCapError, match="ffmpeg (stopped while writing|failed to finish)"):
        for f in _frames(40, 64, 64):  # the error comes with a later write() or close()
            w.write(f)
        w.close()
    assert list(tmp_path.iterdir()) == []
    assert w.close() is None


_PAGE = """<!doctype html><html><body><pre id="r">pending</pre><video id="v" muted></video>
<script>
const v = document.getElementById('v'), r = document.getElementById('r');
v.addEventListener('loadeddata', () => {
  r.textContent = 'ok ' + v.duration + ' ' + v.videoWidth + 'x' + v.videoHeight; });
v.addEventListener('error', () => { r.textContent = 'error ' + (v.error && v.error.code); });
v.src = 'VIDEO';
</script></body></html>"""


def _chromium_probe(tmp_path, video_name: str) -> str:
    page = tmp_path / f"{video_name}.html"
    page.write_text(_PAGE.replace("VIDEO", video_name))
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    proc = subprocess.run(
        [
            exe,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--mute-audio",
            f"--user-data-dir={tmp_path / 'profile'}",
            "--allow-file-access-from-files",
            "--virtual-time-budget=8000",
            "--dump-dom",
            page.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=90,
    )
    dom = proc.stdout
    start = dom.find('<pre id="r">')
    return dom[start + 12 : dom.find("</pre>", start)] if start >= 0 else dom[-500:]


@pytest.mark.slow
@needs_ffmpeg
@pytest.mark.skipif(
    shutil.which("chromium") is None and shutil.which("chromium-browser") is None,
    reason="chromium not installed",
)
@pytest.mark.parametrize("preset", ["veryfast", "ultrafast"])  # ultrafast: the overlay videos'
def test_chromium_plays_the_h264_video(tmp_path, preset):
    with VideoWriter(tmp_path / "h264.mp4", fps=25, preset=preset) as w:
        for f in _frames(25):
            w.write(f)
    result = _chromium_probe(tmp_path, "h264.mp4")
    assert result.startswith("ok "), result
    duration = float(result.split()[1])
    assert duration == pytest.approx(1.0, abs=0.05)
    assert result.split()[2] == "162x122"


@needs_ffmpeg
def test_strided_frames_are_written(tmp_path):
    # views of a larger array (mirrored, every other column) go through the conversion too
    big = np.zeros((64, 160, 3), np.uint8)
    big[:, :80] = (0, 0, 230)
    path = tmp_path / "strided.mp4"
    with VideoWriter(path, fps=10) as w:
        w.write(big[:, ::-2])
        w.write(big[:, ::-2])
    frames, (count, width, height, _) = _read(path)
    assert (count, width, height) == (2, 80, 64)
    assert frames[0][32, 60, 2] > 150 and frames[0][32, 10, 2] < 100  # red on the right
