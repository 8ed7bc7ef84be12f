"""The registered looks of issue 41's research (research/looks.py): one look is the shards' own image, more average
the drive's neighbouring scans in that scan's frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from conftest import TinyGraph
from lakes import lake_splits
from looks import looks_images, window

from keepoff_dagster.radar.motion import sweep_motion
from keepoff_dagster.resources.lake import DataLake


def test_the_window_is_centred_and_shifted_inwards_at_a_drives_ends() -> None:
    assert list(window(5, 10, 3)) == [4, 5, 6] and list(window(5, 10, 5)) == [3, 4, 5, 6, 7]
    assert list(window(0, 10, 3)) == [0, 1, 2] and list(window(9, 10, 3)) == [7, 8, 9]
    assert list(window(1, 2, 5)) == [0, 1]  # a drive shorter than the window: all of it


def test_a_sweep_in_its_own_frame_starts_at_the_origin_whatever_its_heading() -> None:
    yaw = np.array([3.1, 3.13, 3.16 - 2 * np.pi, 3.19 - 2 * np.pi])  # turning left across the +-pi seam
    poses = pd.DataFrame({"x": [10.0, 10.1, 10.2, 10.3], "y": [5.0, 5.0, 5.0, 5.0], "yaw": yaw})
    motion = sweep_motion(poses, (10.0, 5.0, 3.1))
    assert motion.forward[0] == 0 and motion.right[0] == 0 and motion.turn[0] == 0
    assert np.allclose(np.diff(motion.turn), 0.03, atol=1e-3) and motion.turn[-1] > 0  # unwrapped, no jump of 2 pi


def test_one_look_is_the_shards_image_and_three_average_the_neighbours(tiny_graph: TinyGraph, tmp_path: Path) -> None:
    lake = DataLake(root=str(tiny_graph.as_built))
    train, _ = lake_splits(lake, 128)
    one = looks_images(lake, train, 1)
    assert np.array_equal(one, train.images)  # the registration with the scan's own poses is the shards' conversion
    three = looks_images(lake, train, 3, tmp_path)
    steps = [np.abs(np.diff(i.astype(np.int16), axis=-1)).mean() for i in (train.images, three)]
    assert steps[1] < steps[0]  # averaged looks: less speckle between neighbouring pixels
    assert np.corrcoef(three.ravel(), train.images.ravel())[0, 1] > 0.8  # the same ground, registered
    assert np.array_equal(looks_images(lake, train, 3, tmp_path), three) and len(list(tmp_path.glob("*.npz"))) == 1
