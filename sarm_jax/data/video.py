"""MP4 encoding and timestamp-exact decoding with PyAV (LeRobot v3 video files).

LeRobot v3 packs several episodes into one MP4; an episode is the span
`[from_timestamp, to_timestamp)` of its file, and frame i of the episode is the video frame
shown at `from_timestamp + timestamp_i`.  `decode_at` seeks to the span, decodes it once and
returns, for every requested time, the frame whose presentation time is nearest, failing if
none lies within `tolerance_s` (so a video shorter than its parquet is an error, never a
silently repeated last frame).
"""

from __future__ import annotations

import fractions
import os
from typing import Sequence

import numpy as np


class VideoError(ValueError):
    """A video file is missing, unreadable or does not hold the frames asked for."""


def _fps_fraction(fps: float) -> fractions.Fraction:
    return fractions.Fraction(fps).limit_denominator(1001)


class VideoWriter:
    """Appends uint8 RGB frames [n, H, W, 3] to one MP4; frame k is shown at k / fps."""

    def __init__(self, path, fps: float, width: int, height: int, *, codec: str = "libx264",
                 pix_fmt: str = "yuv420p", crf: int | None = None, gop: int | None = None):
        import av

        if pix_fmt == "yuv420p" and (width % 2 or height % 2):
            raise VideoError(f"{path}: {pix_fmt} needs even frame sizes, got {width}x{height}")
        self.path = os.fspath(path)
        self._container = av.open(self.path, mode="w")
        rate = _fps_fraction(fps)
        self._stream = self._container.add_stream(codec, rate=rate)
        self._stream.width, self._stream.height = int(width), int(height)
        self._stream.pix_fmt = pix_fmt
        self._stream.time_base = 1 / rate
        options = {}
        if crf is not None:
            options["crf"] = str(crf)
        if gop is not None:
            options["g"] = str(gop)
        self._stream.options = options
        self.frames = 0

    def write(self, frames: np.ndarray) -> None:
        import av

        frames = np.asarray(frames)
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
            raise VideoError(f"{self.path}: expected uint8 [n, H, W, 3] frames, got {frames.dtype} {frames.shape}")
        if frames.shape[1:3] != (self._stream.height, self._stream.width):
            raise VideoError(f"{self.path}: frames are {frames.shape[2]}x{frames.shape[1]}, the video is "
                             f"{self._stream.width}x{self._stream.height}")
        for f in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts = self.frames
            self.frames += 1
            for packet in self._stream.encode(vf):
                self._container.mux(packet)

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def probe(path) -> dict:
    """Codec, size, frame rate and duration (seconds) of the first video stream."""
    import av

    try:
        with av.open(os.fspath(path)) as c:
            if not c.streams.video:
                raise VideoError(f"{path}: has no video stream")
            s = c.streams.video[0]
            duration = float(s.duration * s.time_base) if s.duration else (c.duration or 0) / 1e6
            return {
                "codec": s.codec_context.name,
                "width": s.codec_context.width,
                "height": s.codec_context.height,
                "pix_fmt": s.codec_context.pix_fmt,
                "fps": float(s.average_rate) if s.average_rate else None,
                "duration_s": duration,
                "frames": int(s.frames),
            }
    except av.FFmpegError as e:
        raise VideoError(f"{path}: cannot open the video ({e})") from None


def decode_at(path, times: Sequence[float], tolerance_s: float, *, what: str = "") -> np.ndarray:
    """uint8 [len(times), H, W, 3]: the frame shown at each time (seconds, non-decreasing).

    `what` is prefixed to error messages (e.g. "episode 3, camera 'top'").
    """
    import av

    times = np.asarray(times, np.float64)
    where = f"{path}{': ' + what if what else ''}"
    if times.size == 0:
        raise VideoError(f"{where}: no frame times requested")
    if np.any(np.diff(times) < 0):
        raise VideoError(f"{where}: frame times must be non-decreasing")
    if not os.path.isfile(path):
        raise VideoError(f"{where}: video file is missing")
    first, last = float(times[0]), float(times[-1])
    found_t: list[float] = []
    found: list[np.ndarray] = []
    try:
        with av.open(os.fspath(path)) as container:
            if not container.streams.video:
                raise VideoError(f"{where}: the file has no video stream")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            if first - tolerance_s > 0:
                # Seek to the key frame at or before the span, then decode forward.
                container.seek(int((first - tolerance_s) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                if t < first - tolerance_s:
                    continue
                if t > last + tolerance_s:
                    break
                found_t.append(t)
                found.append(frame.to_ndarray(format="rgb24"))
    except av.FFmpegError as e:
        raise VideoError(f"{where}: cannot decode the video ({e})") from None
    if not found:
        raise VideoError(f"{where}: the video holds no frame between {first:.4f}s and {last:.4f}s "
                         "(is it shorter than its parquet?)")
    ft = np.asarray(found_t)
    order = np.argsort(ft, kind="stable")  # decode order is presentation order for our codecs, but be safe
    ft = ft[order]
    pos = np.clip(np.searchsorted(ft, times), 1, len(ft) - 1) if len(ft) > 1 else np.zeros(len(times), int)
    if len(ft) > 1:
        left = ft[pos - 1]
        pos = np.where(np.abs(times - left) <= np.abs(ft[pos] - times), pos - 1, pos)
    err = np.abs(ft[pos] - times)
    bad = np.flatnonzero(err > tolerance_s)
    if bad.size:
        i = int(bad[0])
        raise VideoError(
            f"{where}: no video frame within {tolerance_s:.4f}s of t={times[i]:.4f}s (frame {i} of "
            f"{len(times)}); decoded frames in the span end at {ft[-1]:.4f}s "
            "(is the video shorter than its parquet?)"
        )
    return np.stack([found[order[p]] for p in pos])
