"""MP4 videos from RGB frames, through imageio and its ffmpeg plugin (optional extra).

``pip install "nmm_envs[video]"`` installs ``imageio`` and ``imageio-ffmpeg`` (which ships an
ffmpeg binary). They are imported when a :class:`VideoRecorder` is created, not when this module
is imported.

Encoding: H.264 (``libx264``), ``yuv420p`` pixels so that every player can show it. That pixel
format needs even frame sizes: a frame with an odd width or height is padded by one row/column
(a copy of its last one) before encoding, and the video is that padded size.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["VideoRecorder", "require_imageio"]

_HINT = 'writing videos needs imageio and imageio-ffmpeg: pip install "nmm_envs[video]"'


def require_imageio():
    """Import and return ``imageio.v2``, or raise an ImportError that says how to install it."""
    try:
        import imageio.v2 as iio2
        import imageio_ffmpeg  # noqa: F401  (the ffmpeg backend of imageio)
    except ImportError as exc:
        raise ImportError(f"{_HINT} ({exc})") from exc
    return iio2


class VideoRecorder:
    """Writes RGB frames to an MP4 file.

    Parameters
    ----------
    path : str or path-like
        Output file (``.mp4``); its folder must exist. The file is created at the first frame.
    fps : float
        Frames per second (> 0).
    quality : int
        imageio-ffmpeg quality, 0 (worst) to 10 (best).

    Raises
    ------
    ImportError
        If imageio or imageio-ffmpeg is missing (the message says how to install them).

    Examples
    --------
    >>> with VideoRecorder("episode.mp4", fps=10) as rec:   # doctest: +SKIP
    ...     for _ in range(100):
    ...         rec.add_frame(env.render())
    """

    def __init__(self, path, fps: float = 10, quality: int = 7):
        self._iio = require_imageio()
        if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a positive number, got {fps!r}")
        if not (isinstance(quality, (int, np.integer)) and 0 <= quality <= 10):
            raise ValueError(f"quality must be an int in 0..10, got {quality!r}")
        self.path = os.fspath(path)
        folder = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(folder):
            raise FileNotFoundError(f"folder {folder!r} of the video does not exist")
        self.fps = float(fps)
        self.quality = int(quality)
        self._writer = None
        self._shape: tuple[int, int] | None = None
        self._closed = False
        self.frames_written = 0

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def frame_shape(self) -> tuple[int, int] | None:
        """(height, width) of the frames, fixed by the first frame; None before it."""
        return self._shape

    def _validate(self, rgb) -> np.ndarray:
        if not isinstance(rgb, np.ndarray):
            raise ValueError(f"a frame must be a numpy array, got {type(rgb).__name__}")
        if rgb.ndim != 3 or rgb.shape[2] not in (3, 4) or rgb.shape[0] < 2 or rgb.shape[1] < 2:
            raise ValueError(
                f"a frame must have shape (height, width, 3) (RGB; RGBA is accepted and its "
                f"alpha dropped), got {rgb.shape}"
            )
        if rgb.dtype != np.uint8:
            raise ValueError(
                f"a frame must have dtype uint8 (0-255), got {rgb.dtype}; convert float images "
                "with (np.clip(img, 0, 1) * 255).astype(np.uint8)"
            )
        if self._shape is not None and rgb.shape[:2] != self._shape:
            raise ValueError(
                f"all frames must have the same size: the first was {self._shape} "
                f"(height, width), this one is {rgb.shape[:2]}"
            )
        return rgb[..., :3]

    def add_frame(self, rgb: np.ndarray) -> None:
        """Append one frame, an array (height, width, 3) of uint8."""
        if self._closed:
            raise RuntimeError(f"VideoRecorder({self.path!r}) is closed")
        frame = self._validate(rgb)
        if self._shape is None:
            self._shape = frame.shape[:2]
            self._writer = self._iio.get_writer(
                self.path,
                format="FFMPEG",
                mode="I",
                fps=self.fps,
                codec="libx264",
                pixelformat="yuv420p",
                quality=self.quality,
                macro_block_size=1,
                ffmpeg_log_level="error",
            )
        h, w = frame.shape[:2]
        if h % 2 or w % 2:
            frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        self._writer.append_data(np.ascontiguousarray(frame))
        self.frames_written += 1

    def close(self) -> None:
        """Finish the file; idempotent. Without any frame no file is written."""
        if self._closed:
            return
        self._closed = True
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()

    def __enter__(self) -> VideoRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
