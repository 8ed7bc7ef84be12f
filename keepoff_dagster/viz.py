"""Pictures for people: PNGs small enough to inline in Dagster metadata as markdown."""

from __future__ import annotations

import base64
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import cv2
import numpy as np

from keepoff_dagster.formats.files import atomic_path, write_bytes_atomic
from keepoff_dagster.formats.png import encode_image

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure


@cache
def pyplot() -> ModuleType:
    """matplotlib.pyplot on the Agg backend (files only, never a screen), imported when a picture is drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def png_markdown(image: str | Path | np.ndarray, alt: str, max_width: int = 900) -> str:
    """A markdown image with the PNG inlined as base64 (Dagster shows it in the materialisation)."""
    pixels = cv2.imread(str(image), cv2.IMREAD_UNCHANGED) if not isinstance(image, np.ndarray) else image
    if pixels is None:
        raise FileNotFoundError(f"{image}: not a readable image")
    if pixels.shape[1] > max_width:
        scale = max_width / pixels.shape[1]
        pixels = cv2.resize(pixels, (max_width, round(pixels.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    data = encode_image(pixels, "the image")
    return f"![{alt}](data:image/png;base64,{base64.b64encode(data).decode('ascii')})"


def confusion_png(matrices: dict[str, np.ndarray], labels: list[str], path: str | Path) -> Path:
    """Confusion matrices ([true, predicted] counts), one titled panel each, drawn with their counts, as a PNG."""
    fig, axes = pyplot().subplots(1, len(matrices), figsize=(4.0 * len(matrices), 3.8), squeeze=False)
    for ax, (title, matrix) in zip(axes[0], matrices.items(), strict=True):
        ax.imshow(matrix, cmap="Blues")
        for (i, j), count in np.ndenumerate(matrix):
            ax.text(j, i, str(count), ha="center", va="center", color="white" if count > matrix.max() / 2 else "black")
        ax.set_xticks(range(len(labels)), labels)
        ax.set_yticks(range(len(labels)), labels)
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
        ax.set_title(title, fontsize=9)
    return save_figure(fig, path, dpi=90)


def reliability_png(table: pd.DataFrame, ece: float, path: str | Path, title: str) -> Path:
    """A reliability diagram: accuracy against mean confidence per bin (the diagonal is calibrated), clips per bin below."""
    fig, (top, bottom) = pyplot().subplots(2, 1, figsize=(4.2, 4.6), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    width = table["high"] - table["low"]
    top.bar(table["low"], table["accuracy"], width=width, align="edge", color="#4c72b0", edgecolor="white", label="accuracy")
    top.plot([0, 1], [0, 1], "k--", lw=1, label="calibrated")
    top.plot(table["confidence"], table["accuracy"], "o", color="#dd8452", ms=4, label="mean confidence")
    top.set_ylim(0, 1.02)
    top.set_ylabel("accuracy")
    top.legend(fontsize=7, loc="upper left")
    top.set_title(f"{title}\nECE {ece:.4f}", fontsize=9)
    bottom.bar(table["low"], table["clips"], width=width, align="edge", color="#999999", edgecolor="white")
    bottom.set_yscale("log")
    bottom.set_xlim(0, 1)
    bottom.set_xlabel("confidence")
    bottom.set_ylabel("points")
    return save_figure(fig, path, dpi=80)


def overlay(image: np.ndarray, mask: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """RGB uint8 picture of an 8-bit scan with a route mask over it: route green, not route red, unknown untouched."""
    grey = cv2.cvtColor(
        np.clip(image.astype(np.float32) * (255.0 / max(float(np.percentile(image, 99.5)), 1.0)), 0, 255).astype(np.uint8),
        cv2.COLOR_GRAY2RGB,
    )
    out = grey.astype(np.float32)
    for value, colour in ((1, (40, 220, 60)), (0, (230, 40, 40))):
        where = mask == value
        out[where] = (1 - alpha) * out[where] + alpha * np.asarray(colour, np.float32)
    return out.astype(np.uint8)


def trajectory_png(
    tracks: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path, title: str, dots: tuple[str, ...] = ("GPS",)
) -> Path:
    """Trajectories (east, north in metres) on equal axes, as a PNG: a line each, or dots for the names in `dots`."""
    fig, ax = pyplot().subplots(figsize=(5.5, 5.0))
    for name, (east, north) in tracks.items():
        if name in dots:
            ax.plot(east, north, ls="none", marker=".", ms=3, alpha=0.6, label=name)
        elif name == "truth":
            ax.plot(east, north, lw=2.2, color="black", alpha=0.5, label=name)
        else:
            ax.plot(east, north, lw=1.1, label=name)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    return save_figure(fig, path, dpi=80)


GRID_DPI, GRID_PAD, GRID_LINE = 80, 6, 14  # a cell's pixels an inch (as the figures' dpi), the gaps, a title line
GRID_FONT, GRID_SCALE = cv2.FONT_HERSHEY_SIMPLEX, 0.38


def image_grid_png(panels: list[tuple[str, np.ndarray]], path: str | Path, columns: int = 3, size: float = 3.2) -> Path:
    """Titled images (grey, scaled to their own range, or RGB) in a grid of `size` x 80-pixel cells, as a PNG.

    Composed with OpenCV, not matplotlib: a mosaic of images needs no axes or layout engine, and drawing one in
    matplotlib took seconds for each asset that shows its scans.
    """
    cell = round(size * GRID_DPI)
    titles = [_wrapped(title, cell - 2 * GRID_PAD) for title, _ in panels]
    strip = max(len(lines) for lines in titles) * GRID_LINE + GRID_PAD
    rows = -(-len(panels) // columns)
    grid = np.full((rows * (strip + cell + GRID_PAD) + GRID_PAD, columns * (cell + GRID_PAD) + GRID_PAD, 3), 255, np.uint8)
    for k, ((_, image), lines) in enumerate(zip(panels, titles, strict=True)):
        top, left = GRID_PAD + (k // columns) * (strip + cell + GRID_PAD), GRID_PAD + (k % columns) * (cell + GRID_PAD)
        for n, line in enumerate(lines):
            (width, _), _ = cv2.getTextSize(line, GRID_FONT, GRID_SCALE, 1)
            baseline = top + (n + 1) * GRID_LINE - 4
            cv2.putText(grid, line, (left + (cell - width) // 2, baseline), GRID_FONT, GRID_SCALE, (0, 0, 0), 1, cv2.LINE_AA)
        shown = _fitted(_as_rgb(image), cell)
        y, x = top + strip + (cell - shown.shape[0]) // 2, left + (cell - shown.shape[1]) // 2
        grid[y : y + shown.shape[0], x : x + shown.shape[1]] = shown
    write_bytes_atomic(path, encode_image(cv2.cvtColor(grid, cv2.COLOR_RGB2BGR), f"the image grid {path}"))
    return Path(path)


def _wrapped(title: str, width: int) -> list[str]:
    """`title` broken at spaces into lines no wider than `width` pixels (a word longer than that keeps its own line)."""
    lines: list[str] = []
    for word in title.split():
        joined = f"{lines[-1]} {word}" if lines else word
        if lines and cv2.getTextSize(joined, GRID_FONT, GRID_SCALE, 1)[0][0] <= width:
            lines[-1] = joined
        else:
            lines.append(word)
    return lines or [""]


def _as_rgb(image: np.ndarray) -> np.ndarray:
    """An RGB uint8 image as is; a grey one stretched from its minimum to its maximum (as matplotlib's grey map does)."""
    return np.asarray(image, np.uint8) if image.ndim == 3 else cv2.cvtColor(_stretched(image), cv2.COLOR_GRAY2RGB)


def _stretched(image: np.ndarray) -> np.ndarray:
    """A grey image as uint8, its minimum at 0 and its maximum at 255 (all 0 where it is flat)."""
    low, high = float(np.min(image)), float(np.max(image))
    return ((image - low) * (255.0 / (high - low)) if high > low else np.zeros(image.shape)).round().astype(np.uint8)


def _fitted(image: np.ndarray, cell: int) -> np.ndarray:
    """`image` scaled to fit a `cell`-pixel square, aspect kept: nearest pixels up (labels stay crisp), areas down."""
    scale = cell / max(image.shape[:2])
    if scale == 1:
        return image
    size = (max(round(image.shape[1] * scale), 1), max(round(image.shape[0] * scale), 1))
    return cv2.resize(image, size, interpolation=cv2.INTER_NEAREST if scale > 1 else cv2.INTER_AREA)


def feature_examples_png(examples: dict[str, np.ndarray], path: str | Path, title: str) -> Path:
    """One [bands, frames] feature image per terrain side by side, as a PNG: low bands at the bottom, time across, each
    stretched over its own range in the magma colours (an image grid: plain images need no axes)."""
    size = 3.2
    cell = round(size * GRID_DPI)
    panels = []
    for name, image in examples.items():
        grey = _stretched(np.asarray(image, np.float32)[::-1])  # row 0 the highest band, as a spectrogram is read
        magma = cv2.cvtColor(cv2.applyColorMap(grey, cv2.COLORMAP_MAGMA), cv2.COLOR_BGR2RGB)
        scaling = cv2.INTER_NEAREST if max(grey.shape) <= cell else cv2.INTER_AREA
        panels.append((f"{title}, {name}: bands up, 5 ms frames across", cv2.resize(magma, (cell, cell), interpolation=scaling)))
    return image_grid_png(panels, path, columns=len(panels), size=size)


def save_figure(fig: Figure, path: str | Path, dpi: int = 80) -> Path:
    """Lay out (unless the figure has its own layout engine), write as PNG atomically, and close a matplotlib figure."""
    if fig.get_layout_engine() is None:
        fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    pyplot().close(fig)
    return Path(path)


def route_map_png(
    panels: dict[str, tuple[np.ndarray, np.ndarray]],
    extent: tuple[float, float, float, float],
    track: np.ndarray,
    path: str | Path,
    title: str,
) -> Path:
    """Route maps (probability [rows, columns], row 0 north; known bool) over the drive's track, east and north in metres.

    Never-observed cells are light grey; the probability runs from dark (not route) to light (route).
    """
    plt = pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 4.8), squeeze=False)
    cmap = plt.get_cmap("cividis").with_extremes(bad="#d9d9d9")
    for ax, (name, (probability, known)) in zip(axes[0], panels.items(), strict=True):
        shown = ax.imshow(
            np.ma.masked_where(~known, probability), cmap=cmap, vmin=0, vmax=1, extent=extent, interpolation="nearest"
        )
        ax.plot(track[:, 0], track[:, 1], color="#e0301e", lw=1.2, label="radar track (fused)")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_title(name, fontsize=9)
        ax.legend(fontsize=7, loc="lower right")
    fig.colorbar(shown, ax=axes[0].tolist(), shrink=0.8, label="route probability")
    fig.suptitle(title, fontsize=10)
    fig.set_layout_engine("constrained")  # keeps the shared colour bar clear of the panels
    return save_figure(fig, path, dpi=80)
