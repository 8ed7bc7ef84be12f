"""Each hand-written fast path of the segmentation computes what the plain NumPy or SciPy expression it replaced
computes, exactly: the masks reduced to the training width, the ring medians the brightness baselines subtract, and the
confusion counts every route figure is made of."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from keepoff_dagster.formats.cartesian import pixel_ranges
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.segmentation.data import reduce_any, reduce_labels, reduce_truth
from keepoff_dagster.segmentation.metrics import confusion
from keepoff_dagster.segmentation.threshold import ring_medians


@settings(max_examples=40, deadline=None)
@given(width=st.sampled_from([8, 9, 31, 64, 256]), levels=st.integers(1, 256), seed=st.integers(0, 2**16))
def test_ring_medians_are_scipys_medians_of_each_ring(width: int, levels: int, seed: int) -> None:
    """Few levels (ties, rings of one value) and many; odd and even ring counts (the mean of the middle two)."""
    image = np.random.default_rng(seed).integers(0, levels, (width, width)).astype(np.uint8)
    ring = pixel_ranges(width).astype(np.int64)
    expected = ndimage.median(image.astype(np.float32), labels=ring, index=np.arange(ring.max() + 1))
    np.testing.assert_array_equal(ring_medians(image), np.asarray(expected))


def test_ring_medians_refuse_a_scan_that_is_not_uint8() -> None:
    with pytest.raises(TypeError, match="uint8"):
        ring_medians(np.zeros((8, 8), np.float32))


def _confusion_as_it_was(predicted: np.ndarray, truth: np.ndarray, region: np.ndarray | None) -> dict[str, int]:
    known = truth != UNKNOWN
    if region is not None:
        known &= region
    p, t = (predicted == ROUTE) & known, (truth == ROUTE) & known
    abstain = (predicted == UNKNOWN) & known
    return {
        "tp": int((p & t).sum()),
        "fp": int((p & ~t).sum()),
        "fn": int((~p & t & ~abstain).sum()),
        "tn": int((~p & ~t & known & ~abstain).sum()),
        "unknown_route": int((abstain & t).sum()),
        "unknown_not_route": int((abstain & ~t).sum()),
    }


@settings(max_examples=60, deadline=None)
@given(
    shape=st.sampled_from([(1, 4, 4), (3, 16, 16), (2, 33, 33)]),
    abstaining=st.booleans(),
    with_region=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_confusion_counts_what_the_boolean_sums_counted(
    shape: tuple[int, ...], abstaining: bool, with_region: bool, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    classes = np.array([ROUTE, NOT_ROUTE, UNKNOWN], np.uint8)
    predicted = rng.choice(classes if abstaining else classes[:2], shape)
    truth = rng.choice(classes, shape)
    region = rng.random(shape[1:]) < 0.5 if with_region else None
    counts = confusion(predicted, truth, region)
    assert counts == _confusion_as_it_was(predicted, truth, region)
    assert all(type(v) is int for v in counts.values())  # JSON and tables take them as they are


def _blocks(mask: np.ndarray, factor: int) -> np.ndarray:
    w = mask.shape[0] // factor
    return mask[: w * factor, : w * factor].reshape(w, factor, w, factor)


def _labels_as_they_were(mask: np.ndarray, factor: int) -> np.ndarray:
    blocks = _blocks(mask, factor)
    route, other = (blocks == ROUTE).any(axis=(1, 3)), (blocks == NOT_ROUTE).any(axis=(1, 3))
    out = np.full(route.shape, UNKNOWN, np.uint8)
    out[route & ~other], out[other & ~route] = ROUTE, NOT_ROUTE
    return out


def _truth_as_it_was(mask: np.ndarray, factor: int) -> np.ndarray:
    blocks = _blocks(mask, factor)
    route, other = (blocks == ROUTE).sum(axis=(1, 3)), (blocks == NOT_ROUTE).sum(axis=(1, 3))
    out = np.where(route > other, ROUTE, NOT_ROUTE).astype(np.uint8)
    out[route + other == 0] = UNKNOWN
    return out


@settings(max_examples=60, deadline=None)
@given(width=st.integers(4, 40), factor=st.integers(2, 4), known=st.floats(0.0, 1.0), seed=st.integers(0, 2**16))
def test_masks_reduced_by_strided_planes_are_the_block_reductions(width: int, factor: int, known: float, seed: int) -> None:
    """Sparse and dense labels, widths the factor does not divide (the last pixels dropped, as before)."""
    rng = np.random.default_rng(seed)
    mask = np.where(rng.random((width, width)) < known, rng.choice([ROUTE, NOT_ROUTE], (width, width)), UNKNOWN)
    mask = mask.astype(np.uint8)
    np.testing.assert_array_equal(reduce_labels(mask, factor), _labels_as_they_were(mask, factor))
    np.testing.assert_array_equal(reduce_truth(mask, factor), _truth_as_it_was(mask, factor))
    flags = (rng.random((width, width)) < known).astype(np.uint8)
    reduced = reduce_any(flags, factor)
    assert reduced.dtype == flags.dtype
    np.testing.assert_array_equal(reduced, _blocks(flags, factor).max(axis=(1, 3)))
