"""The frame writers (PNG, GIF, MP4) round-trip a known picture."""

from __future__ import annotations

import numpy as np
import pytest

from lapp_cli.evaluation.render import GifSink, Mp4Sink, PngSink

pytestmark = pytest.mark.unit


# --- frame writers --------------------------------------------------------------------------------


def frames(n: int, w: int = 64, h: int = 48) -> list[np.ndarray]:
    out = []
    for k in range(n):
        f = np.zeros((h, w, 3), dtype=np.uint8)
        f[:, :, 2] = 90
        f[10:30, 4 * k:4 * k + 12] = (230, 120, 20)  # a box moving right
        out.append(f)
    return out


def test_frame_writers_round_trip(tmp_path) -> None:
    import imageio.v2 as imageio
    from PIL import Image

    png = PngSink(tmp_path / "png")
    gif = GifSink(tmp_path / "a.gif", fps=10)
    mp4 = Mp4Sink(tmp_path / "a.mp4", fps=10)
    shots = frames(8, w=64, h=48)
    for sink in (png, gif, mp4):
        for f in shots:
            sink.add(f)
        sink.close()
    files = sorted((tmp_path / "png").glob("frame_*.png"))
    assert len(files) == 8 and np.array_equal(np.asarray(Image.open(files[3])), shots[3])
    with Image.open(tmp_path / "a.gif") as img:
        assert img.n_frames == 8 and img.info["duration"] == 100
    reader = imageio.get_reader(tmp_path / "a.mp4")
    decoded = list(reader.iter_data())
    reader.close()
    assert len(decoded) == 8 and decoded[0].shape == (48, 64, 3)
    assert np.abs(decoded[5].astype(int) - shots[5]).mean() < 12  # lossy, but the same picture
