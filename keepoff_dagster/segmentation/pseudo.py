"""Pseudo-labels from the stage-1 model: tiled, rotation-averaged predictions of whole training scans.

Each scan is rotated about its centre (0 and a few random angles), cut into overlapping tiles
the size stage 1 saw, each tile segmented, the tiles folded back (overlaps averaged), rotated
back, and the rotations averaged where they saw the pixel. Confident pixels become labels;
the audio's own labels take precedence. (Pseudo-labels from the drive's route map were measured and dropped:
docs/research_log.md, round three.)
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)

from keepoff_dagster.formats.cartesian import pixel_ranges
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.radar.labels import label_precision, summarise_precision
from keepoff_dagster.radar.shards import png_bytes
from keepoff_dagster.segmentation.config import PseudoLabelConfig
from keepoff_dagster.segmentation.data import ScanSet, normalise
from keepoff_dagster.segmentation.runtime import CompiledUNet, for_scans
from keepoff_dagster.segmentation.unet import UNet


def _rotate(x: torch.Tensor, angle: float, mode: str) -> torch.Tensor:
    """`x` [B, C, H, W] turned by `angle` about its centre (corners from outside are 0); angle 0 returns `x` itself."""
    if not angle:
        return x
    c, s = math.cos(angle), math.sin(angle)
    theta = torch.tensor([[[c, -s, 0.0], [s, c, 0.0]]], dtype=x.dtype, device=x.device).repeat(len(x), 1, 1)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode=mode, padding_mode="zeros", align_corners=False)


def tile_padding(width: int, tile: int, stride: int) -> int:
    """Pixels added to a scan's right and bottom so that tiles of `tile` at `stride` cover it exactly."""
    return (-(width - tile)) % stride


@torch.no_grad()
def tiled_probability(model: UNet | CompiledUNet, image: torch.Tensor, tile: int, stride: int, batch: int = 64) -> torch.Tensor:
    """Route probability [1, 1, W, W] of one normalised scan from overlapping tiles (overlaps averaged)."""
    width = image.shape[-1]
    pad = tile_padding(width, tile, stride)
    padded = F.pad(image, (0, pad, 0, pad))
    size = padded.shape[-1]
    tiles = F.unfold(padded, tile, stride=stride)  # [1, tile*tile, L]
    count = tiles.shape[-1]
    tiles = tiles[0].T.reshape(count, 1, tile, tile)
    probs = torch.cat([torch.sigmoid(model(tiles[k : k + batch])) for k in range(0, count, batch)])
    folded = F.fold(probs.reshape(count, -1).T[None], size, tile, stride=stride)
    weight = F.fold(torch.ones_like(probs).reshape(count, -1).T[None], size, tile, stride=stride)
    return (folded / weight.clamp_min(1))[..., :width, :width]


@torch.no_grad()
def pseudo_probability(
    model: UNet | CompiledUNet,
    image: np.ndarray,
    config: PseudoLabelConfig,
    rng: np.random.Generator,
    device: torch.device | str = "cpu",
) -> np.ndarray:
    """Rotation-averaged tiled route probability [W, W] of one normalised scan, computed on `device`."""
    model.eval().to(device)
    x = torch.from_numpy(np.ascontiguousarray(image))[None, None].to(device)
    angles = [0.0, *rng.uniform(0, 2 * math.pi, max(config.rotations - 1, 0)).tolist()]
    total, seen = torch.zeros_like(x), torch.zeros_like(x)
    for angle in angles:
        probability = tiled_probability(model, _rotate(x, angle, "bilinear"), config.tile, config.stride)
        valid = _rotate(torch.ones_like(x), angle, "nearest")
        back = _rotate(probability * valid, -angle, "bilinear")
        back_valid = _rotate(valid, -angle, "nearest")
        total += back * back_valid
        seen += back_valid
    return (total / seen.clamp_min(1))[0, 0].cpu().numpy()


def ring_cuts(probability: np.ndarray, config: PseudoLabelConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel (route, not-route) cuts [W, W]: the global cuts, widened in each ring about the radar (the scan's
    centre) to its `ring_route_share` / `ring_not_route_share` quantiles, never past p = 0.5; beyond the disc, the
    global cuts."""
    route_at = np.full(probability.shape, config.route_above, np.float32)
    not_route_at = np.full(probability.shape, config.not_route_below, np.float32)
    if config.rings <= 0:
        return route_at, not_route_at
    half = probability.shape[-1] / 2
    ring = (pixel_ranges(probability.shape[-1]) / half * config.rings).astype(int)  # cached per width
    for k in range(config.rings):
        inside = ring == k
        values = probability[inside]
        values = values[np.isfinite(values)]  # a route map's view is NaN where no scan looked
        if values.size:
            route_at[inside] = max(min(config.route_above, np.quantile(values, 1 - config.ring_route_share)), 0.5)
            not_route_at[inside] = min(max(config.not_route_below, np.quantile(values, config.ring_not_route_share)), 0.5)
    return route_at, not_route_at


def merge_labels(probability: np.ndarray, audio_labels: np.ndarray, config: PseudoLabelConfig) -> np.ndarray:
    """Confident pseudo-labels where the audio said nothing (none where the probability is NaN); the audio's labels
    everywhere it did."""
    merged = np.full(probability.shape, UNKNOWN, np.uint8)
    route_at, not_route_at = ring_cuts(probability, config)
    merged[probability >= route_at] = ROUTE
    merged[(probability <= not_route_at) & (probability < route_at)] = NOT_ROUTE
    merged[audio_labels != UNKNOWN] = audio_labels[audio_labels != UNKNOWN]
    return merged


SOURCES = ("audio", "pseudo (where the audio said nothing)", "merged")


def _probability_png(probability: np.ndarray) -> bytes:
    """A probability [W, W] as 8-bit PNG bytes."""
    return png_bytes(np.round(np.nan_to_num(probability, nan=0.5) * 255).astype(np.uint8))


def pseudo_label_scans(
    model: UNet,
    scans: ScanSet,
    config: PseudoLabelConfig,
    rng: np.random.Generator,
    on_progress: Callable[[int], None] | None = None,
    device: torch.device | str = "cpu",
) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """Pseudo-label every scan of a set on `device`: (a shard table a row a scan, the label sources' pixels and
    precision or None).

    The table holds the merged labels and the probability they were cut from as PNG bytes with the pixel
    counts of each source; the sources table needs the scans' hand labels. One scan is in memory at a time.
    """
    images = normalise(scans.images)
    width = scans.images.shape[-1]
    side = (width + tile_padding(width, config.tile, config.stride) - config.tile) // config.stride + 1
    tiles = side**2  # a scan's tiles, as tiled_probability cuts them
    work = len(scans) * max(config.rotations, 1) * tiles * config.tile**2
    model = for_scans(model, device, config.tile, config.tile, pixels=work)  # OpenVINO where the tiles pay for it

    def own(k: int) -> tuple[np.ndarray, np.ndarray]:
        """The scan's own probability and merged labels (the progress counts these, the costly part)."""
        probability = pseudo_probability(model, images[k], config, rng, device)
        if on_progress:
            on_progress(k + 1)
        return probability, merge_labels(probability, scans.labels[k], config)

    labelled = ((merged, _probability_png(p)) for p, merged in map(own, range(len(scans))))
    rows, quality = [], {name: [] for name in SOURCES}
    for k, (merged, probability_png) in enumerate(labelled):
        only_pseudo = np.where(scans.labels[k] == UNKNOWN, merged, UNKNOWN).astype(np.uint8)
        if scans.hand_labels is not None:
            for name, source in zip(SOURCES, (scans.labels[k], only_pseudo, merged), strict=True):
                quality[name].append(label_precision(source, scans.hand_labels[k]))
        rows.append(
            {
                "sequence_id": str(scans.sequence_ids[k]),
                "timestamp": int(scans.timestamps[k]),
                "train_width": int(width),
                "pseudo_label_png": png_bytes(merged),
                "probability_png": probability_png,
                "audio_labelled": int((scans.labels[k] != UNKNOWN).sum()),
                "pseudo_labelled": int((only_pseudo != UNKNOWN).sum()),
            }
        )
    if scans.hand_labels is None:
        return pd.DataFrame(rows), None
    counts_of = {name: pd.DataFrame(q) for name, q in quality.items()}
    sources = pd.DataFrame(
        [
            {
                "labels": name,
                "pixels labelled": int(counts[["route_labelled", "non_route_labelled"]].sum().sum()),
                **summarise_precision(counts),
            }
            for name, counts in counts_of.items()
        ]
    )
    return pd.DataFrame(rows), sources
