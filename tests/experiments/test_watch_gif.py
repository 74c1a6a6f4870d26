"""GIF export helper: frame count, upscaling, overlay, input validation."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from experiments import watch as video


def test_save_gif_round_trip(tmp_path):
    frames = np.zeros((5, 8, 6, 3), np.uint8)
    for t in range(5):
        frames[t, :, :, 0] = 40 * t
    path = video.save_gif(frames, tmp_path / "ep.gif", fps=10, scale=3, overlay=video.text_overlay(["a", "b"]))
    im = Image.open(path)
    assert im.n_frames == 5 and im.size == (18, 24)


def test_side_by_side_and_errors(tmp_path):
    a = np.zeros((3, 8, 8, 3), np.uint8)
    b = np.zeros((3, 4, 5, 3), np.uint8)
    assert video.side_by_side(a, b, gap=2).shape == (3, 8, 15, 3)
    with pytest.raises(ValueError, match="uint8"):
        video.save_gif(a.astype(np.float32), tmp_path / "x.gif")
    with pytest.raises(ValueError, match="T, H, W, 3"):
        video.save_gif(a[0], tmp_path / "x.gif")
    with pytest.raises(ValueError, match="scale"):
        video.upscale(a, 0)
