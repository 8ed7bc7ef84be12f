"""The pictures assets show: the image grid keeps each panel's pixels where a person looks for them."""

from pathlib import Path

import cv2
import numpy as np

from keepoff_dagster.viz import GRID_DPI, GRID_PAD, image_grid_png


def test_the_grid_places_each_panel_under_its_title_with_its_own_pixels(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    size = 64 / GRID_DPI  # a 64-pixel cell: panels of 64 pixels are shown as they are
    rgb = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    grey = rng.integers(10, 20, (64, 64)).astype(np.uint8)  # stretched to 0..255, as a grey colour map shows it
    small = np.zeros((32, 32, 3), np.uint8)  # scaled up by nearest pixels
    small[:16] = (255, 0, 0)
    path = image_grid_png([("rgb", rgb), ("grey", grey), ("small", small)], tmp_path / "grid.png", columns=2, size=size)
    grid = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    strip = next(y for y in range(GRID_PAD, grid.shape[0]) if np.array_equal(grid[y, GRID_PAD : GRID_PAD + 64], rgb[0]))
    assert (grid[GRID_PAD:strip, GRID_PAD : GRID_PAD + 64] < 128).any()  # the title, drawn above its panel
    assert np.array_equal(grid[strip : strip + 64, GRID_PAD : GRID_PAD + 64], rgb)
    right = 2 * GRID_PAD + 64
    expected = ((grey - grey.min()) * (255.0 / (grey.max() - grey.min()))).round()
    assert np.array_equal(grid[strip : strip + 64, right : right + 64, 0], expected)
    below = strip + 64 + GRID_PAD + (strip - GRID_PAD)
    assert np.array_equal(grid[below : below + 32, GRID_PAD], np.tile([255, 0, 0], (32, 1)))  # the red half, twice as tall
    assert np.array_equal(grid[below + 32 : below + 64, GRID_PAD], np.zeros((32, 3)))
    assert grid.shape[1] == 3 * GRID_PAD + 2 * 64 and (grid[:, -GRID_PAD:] == 255).all()  # two columns, white between
