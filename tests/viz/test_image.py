"""Contact sheets, PNG and GIF files."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from fite.errors import ConfigError, ShapeError
from fite.viz.image import LABEL_PX, contact_sheet, save_gif, save_png


def _tiles(n, h=20, w=30):
    return [np.full((h, w, 3), 40 * k, np.uint8) for k in range(n)]


def test_contact_sheet_layout():
    sheet = contact_sheet(_tiles(5), ncols=3, pad=2)
    assert sheet.shape == (2 + 2 * (20 + 2), 2 + 3 * (30 + 2), 3) and sheet.dtype == np.uint8
    assert (sheet[2:22, 2 + 32: 2 + 62] == 40).all()  # second tile, first row
    assert (sheet[24:44, 2 + 64: 2 + 94] == 255).all()  # sixth cell is empty


def test_contact_sheet_labels_and_title():
    plain = contact_sheet(_tiles(2), ncols=2)
    sheet = contact_sheet(_tiles(2), ncols=2, labels=["frame 0", "frame 10"], title="walk")
    assert sheet.shape[0] > plain.shape[0] + LABEL_PX and sheet.shape[1] == plain.shape[1]
    assert (sheet[: 20] < 128).any()  # the title is drawn in dark ink
    with pytest.raises(ConfigError, match="labels"):
        contact_sheet(_tiles(2), ncols=2, labels=["a"])
    with pytest.raises(ShapeError, match="images"):
        contact_sheet([np.zeros((4, 4, 3))], ncols=1)


def test_save_png_and_gif(tmp_path):
    img = contact_sheet(_tiles(3), ncols=3)
    save_png(tmp_path / "a" / "x.png", img)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "a" / "x.png")), img)
    save_gif(tmp_path / "x.gif", _tiles(4), fps=10)
    with Image.open(tmp_path / "x.gif") as g:
        assert g.n_frames == 4 and g.size == (30, 20) and g.info["duration"] == 100
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "x.gif"]  # no temporary files left
    with pytest.raises(ShapeError, match="GIF frames differ"):
        save_gif(tmp_path / "y.gif", _tiles(1) + _tiles(1, h=5), fps=5)
    with pytest.raises(ShapeError, match="image"):
        save_png(tmp_path / "z.png", np.zeros((3, 3, 2), np.uint8))
