"""Episode videos: MP4 through OpenCV (part of the pinned LIBERO stack), or an animated GIF through
Pillow where OpenCV is missing or cannot write MP4."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

FPS = 20
"""LIBERO's control frequency: the video plays in real time."""


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: int = FPS) -> Path:
    """Writes RGB ``frames`` (HxWx3 uint8, all the same size) to ``path`` (``.mp4``); falls back to
    ``.gif`` beside it. Returns the file written."""
    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames[0].shape[:2]
    try:
        import cv2
    except ImportError:
        cv2 = None
    if cv2 is not None and path.suffix == ".mp4":
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (int(width), int(height)))
        if writer.isOpened():
            try:
                for frame in frames:
                    writer.write(np.ascontiguousarray(frame[:, :, ::-1]))  # OpenCV wants BGR
            finally:
                writer.release()
            if path.is_file() and path.stat().st_size > 0:
                return path
    from PIL import Image

    gif = path.with_suffix(".gif")
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    images[0].save(gif, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return gif
