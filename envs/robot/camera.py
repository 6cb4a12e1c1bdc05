"""A camera through OpenCV, framed like the goal photos: the largest centred square of the frame
(or of a crop box of it), resized with anti-aliasing to the task's image size.

A crop box lets a physical camera, whose field of view is wider and not square, show the scene
the simulator's camera shows. Needs the optional extra `robot` (`opencv-python-headless`).
"""

from __future__ import annotations

import numpy as np
from PIL import Image

from envs.goals import centre_square
from envs.robot.protocol import RobotError


def frame_to_image(bgr: np.ndarray, size: int, crop: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """uint8 (size, size, 3) RGB from an OpenCV BGR frame; `crop` is (left, top, right, bottom)
    as fractions of the frame's width and height."""
    rgb = np.ascontiguousarray(bgr[..., ::-1])
    if crop is not None:
        height, width = rgb.shape[:2]
        left, top, right, bottom = crop
        rgb = rgb[round(top * height) : round(bottom * height), round(left * width) : round(right * width)]
    return centre_square(Image.fromarray(rgb), size)


def check_crop(crop: tuple[float, float, float, float] | None) -> None:
    if crop is not None and not (len(crop) == 4 and 0 <= crop[0] < crop[2] <= 1 and 0 <= crop[1] < crop[3] <= 1):
        raise RobotError(
            f"camera crop must be (left, top, right, bottom) fractions with left < right, top < bottom: {crop}"
        )


class OpenCVCamera:
    """Frames from `source` (a device index such as 0, or a video file or stream URL), at `size`.

    Opening checks that a first frame arrives. `grab` returns None when a frame is dropped.
    """

    def __init__(self, source: int | str, size: int, crop: tuple[float, float, float, float] | None = None):
        check_crop(crop)
        try:
            import cv2
        except ImportError as error:
            raise RobotError("the camera needs OpenCV: pip install 'r3l_jax[robot]'") from error
        self.size, self.crop = size, crop
        self.capture = cv2.VideoCapture(source)
        if not self.capture.isOpened():
            raise RobotError(f"camera {source!r} cannot be opened")
        ok, _ = self.capture.read()
        if not ok:
            self.capture.release()
            raise RobotError(f"camera {source!r} opened but gives no frames")

    def grab(self) -> np.ndarray | None:
        ok, frame = self.capture.read()
        return frame_to_image(frame, self.size, self.crop) if ok else None

    def close(self) -> None:
        self.capture.release()
