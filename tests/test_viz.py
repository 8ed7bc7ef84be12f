"""The pictures assets show: the image grid and the feature examples keep each panel's pixels where a person looks for them."""

from pathlib import Path

import cv2
import numpy as np

from keepoff_dagster.viz import GRID_DPI, GRID_PAD, feature_examples_png, image_grid_png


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


def test_feature_examples_show_low_bands_at_the_bottom_each_stretched_over_its_own_range(tmp_path: Path) -> None:
    bands = np.linspace(0.0, 1.0, 64)[:, None].repeat(100, axis=1)  # [bands, frames]: brightest in the highest band
    path = feature_examples_png({"grass": bands, "gravel": 3.0 + 0.01 * bands}, tmp_path / "examples.png", "gammatonegram")
    grid = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    cell = round(3.2 * GRID_DPI)
    assert grid.shape[1] == 3 * GRID_PAD + 2 * cell  # a panel a terrain, side by side
    bottom = grid.shape[0] - GRID_PAD - 1
    for left in (GRID_PAD, 2 * GRID_PAD + cell):  # each its own range: a hundredth of the first's spread, the same colours
        column = grid[bottom - cell + 1 : bottom + 1, left + cell // 2].astype(int)
        assert column[0].sum() > column[-1].sum() + 300  # the highest band on top, bright; the lowest below, dark
        assert np.abs(column - grid[bottom - cell + 1 : bottom + 1, GRID_PAD + cell // 2]).max() <= 2
