"""Rollout videos: uint8 frames to an animated GIF (Pillow) or an MP4 (imageio with ffmpeg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image


def upscale(frames: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour upscaling of (..., H, W, C) images, so 32x32 pixels stay visible."""
    return np.repeat(np.repeat(frames, factor, axis=-3), factor, axis=-2)


def write_video(frames, path: str | Path, fps: float = 10.0, scale: int = 1) -> Path:
    """Writes uint8 frames (T, H, W, 3) as ``.gif`` or ``.mp4`` (by the path's suffix), each
    pixel shown as ``scale x scale``. Returns the path."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"expected uint8 frames of shape (T, H, W, 3) with T >= 1, got {frames.dtype} {frames.shape}")
    path = Path(path)
    frames = upscale(frames, scale)
    if path.suffix.lower() == ".gif":
        first, *rest = (Image.fromarray(frame) for frame in frames)
        first.save(path, save_all=True, append_images=rest, duration=round(1000 / fps), loop=0)
    elif path.suffix.lower() == ".mp4":
        try:
            import imageio.v3 as iio
        except ImportError as error:
            raise RuntimeError(
                "writing MP4 needs imageio with ffmpeg: pip install 'imageio[ffmpeg]'; or write a .gif"
            ) from error
        iio.imwrite(path, frames, fps=fps, codec="libx264", macro_block_size=1)
    else:
        raise ValueError(f"{path}: write a .gif or an .mp4")
    return path
