"""The label ladder's label-free factor and its ceiling plot (research/label_ladder.py, issue 41)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from conftest import TinyGraph
from label_ladder import (
    from_polar,
    read_rows,
    run_key,
    stage_at,
    steps_plot,
    to_polar,
    track_distance_m,
    unlike_labels,
    unlike_route,
)
from lakes import lake_splits

from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.presets import curriculum
from keepoff_dagster.resources.lake import DataLake


def test_unlike_the_route_is_beyond_its_band_by_the_margin_above_or_either_side() -> None:
    smoothed = np.array([0.0, 0.35, 0.5, 0.65, 1.0])
    assert unlike_route(smoothed, 0.4, 0.6, 0.1, bright_only=True).tolist() == [False, False, False, False, True]
    assert unlike_route(smoothed, 0.4, 0.6, 0.1, bright_only=False).tolist() == [True, False, False, False, True]


def test_the_unlike_labels_add_only_not_route_near_the_track_and_keep_the_audios(tiny_graph: TinyGraph) -> None:
    train, _ = lake_splits(DataLake(root=str(tiny_graph.as_built)), 128)
    near = track_distance_m(train) <= 12.0
    bright, either = (unlike_labels(train, 5, bright_only=flag) for flag in (True, False))
    audio = train.labels != UNKNOWN
    for labels in (bright, either):
        assert np.array_equal(labels[audio], train.labels[audio])  # the audio's labels where it gave them
        added = (labels != train.labels) & ~audio
        assert added.any() and (labels[added] == NOT_ROUTE).all() and near[added].all()
    assert ((bright != UNKNOWN) <= (either != UNKNOWN)).all()  # brighter is one side of unlike


def test_the_ceiling_plot_draws_each_park_from_the_ladders_rows(tmp_path: Path) -> None:
    rows = [
        {
            "park": park,
            "rung": rung,
            "seed": 0,
            "steps": steps,
            "short_average_ranking": 0.3 + steps / 1e5,
            "long_average_ranking": 0.1,
            "short_oracle_threshold": 0.26,
        }
        for park in ("demo seed 0", "demo seed 1")
        for rung in ("hand", "hand-pu", "audio-pu")
        for steps in (700, 2800)
    ]
    runs = tmp_path / "runs.jsonl"
    runs.write_text("\n".join(map(json.dumps, rows)))
    out = tmp_path / "ceiling.png"
    steps_plot([str(runs)], out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_wider_training_width_keeps_the_crops_and_the_deformation_in_metres() -> None:
    stage = curriculum("demo").stage1
    wider = stage_at(stage, 512, 256)
    assert wider.crop == 2 * stage.crop and wider.iterations == stage.iterations
    assert wider.augment.elastic_alpha_px == 2 * stage.augment.elastic_alpha_px
    assert wider.augment.elastic_sigma_px == 2 * stage.augment.elastic_sigma_px
    assert stage_at(stage, 256, 256) == stage


def test_runs_from_before_a_setting_count_as_its_default() -> None:
    old = {"rung": "hand-pu", "seed": 0, "steps": 700}
    assert run_key(old) == run_key(old | {"looks": 1, "unet_width": 8, "train_width": 256, "polar": False})
    assert run_key(old) != run_key(old | {"unet_width": 16}) != run_key(old | {"polar": True})


def test_the_polar_frame_keeps_a_ring_a_column_and_labels_outside_the_square_unknown() -> None:
    width = 64
    yy, xx = np.mgrid[:width, :width] - (width - 1) / 2
    ring = (np.abs(np.hypot(yy, xx) - 20) < 2).astype(np.float32)  # a ring 20 px from the radar
    polar = to_polar(ring[None])[0]
    columns = polar.mean(axis=0)  # every azimuth sees it at the same range
    assert abs(int(np.argmax(columns)) - round(20 / (width / np.sqrt(2)) * width)) <= 1
    assert polar[:, np.argmax(columns)].min() > 0.5
    back = from_polar(polar[None])[0]
    assert np.abs(back - ring)[np.hypot(yy, xx) < 30].mean() < 0.1
    mask = np.full((1, width, width), NOT_ROUTE, np.uint8)
    mask[0, :, :4] = ROUTE
    labels = to_polar(mask, labels=True)[0]
    assert set(np.unique(labels)) == {NOT_ROUTE, ROUTE, UNKNOWN}  # the corners' diagonal reaches past the square
    assert (labels[:, : width // 2] != UNKNOWN).all()  # within the inscribed disc everything is inside


def test_a_run_in_two_files_counts_once_as_the_later_file_has_it(tmp_path: Path) -> None:
    run = {"park": "demo seed 0", "rung": "audio-pu", "seed": 0, "steps": 700, "short_average_ranking": 0.2}
    first, rerun = tmp_path / "first.jsonl", tmp_path / "rerun.jsonl"
    first.write_text(json.dumps(run) + "\n" + json.dumps(run | {"seed": 1}))
    rerun.write_text(json.dumps(run | {"short_average_iou_at_share_cut": 0.25}))
    rows = read_rows([str(first), str(rerun)])
    assert sorted(rows["seed"]) == [0, 1]
    assert rows.set_index("seed").loc[0, "short_average_iou_at_share_cut"] == 0.25
