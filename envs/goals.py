"""Goal images: a user's own photos of success, the real-robot path, where goal images are all
a user provides.

``load_goal_images(folder, size)`` reads every PNG or JPEG in a folder, centre-crops it to a
square, resizes it with anti-aliasing to the policy's image size and returns a uint8 batch; a
file that is not a readable 3-channel image stops it with one error naming every such file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class GoalImageError(ValueError):
    """A goal-image folder that cannot be used as it is; the message names each bad file."""


def _read_rgb(path: Path, size: int) -> np.ndarray:
    """uint8 (size, size, 3) from one image file; raises GoalImageError with the reason."""
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise GoalImageError(f"{path}: not a PNG or JPEG file (expected one of {', '.join(IMAGE_SUFFIXES)})")
    try:
        with Image.open(path) as image:
            image.load()
            bands = image.getbands()
            if len(bands) != 3:
                raise GoalImageError(f"{path}: {len(bands)} channel(s) ({image.mode}), expected 3 (RGB); "
                                     "convert it to RGB")
            image = image.convert("RGB")
    except (UnidentifiedImageError, OSError, SyntaxError) as error:
        raise GoalImageError(f"{path}: unreadable or corrupt image ({error})") from None
    side = min(image.size)
    left, top = (image.width - side) // 2, (image.height - side) // 2
    square = image.crop((left, top, left + side, top + side))
    return np.asarray(square.resize((size, size), Image.Resampling.LANCZOS, reducing_gap=3.0), np.uint8)


def load_goal_images(folder: str | Path, size: int = 32) -> np.ndarray:
    """uint8 (n, size, size, 3) from every image of ``folder``, in file-name order.

    Hidden files (names starting with '.') and sub-folders are ignored; any other file must be
    a readable PNG or JPEG with 3 channels, or the whole load fails with one GoalImageError
    naming every bad file."""
    folder = Path(folder)
    if not folder.is_dir():
        raise GoalImageError(f"{folder}: not a folder of goal images")
    paths = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    if not paths:
        raise GoalImageError(f"{folder}: no goal images (PNG or JPEG) found")
    images, problems = [], []
    for path in paths:
        try:
            images.append(_read_rgb(path, size))
        except GoalImageError as error:
            problems.append(str(error))
    if problems:
        listing = "\n  ".join(problems)
        raise GoalImageError(f"{len(problems)} bad goal image file(s) in {folder}:\n  {listing}")
    return np.stack(images)
