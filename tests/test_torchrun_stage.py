"""A training asset under torchrun, launched through Dagster Pipes, on a copy of the session's tiny lake as built (its
own instance and tracking store): a module of its own so that it runs beside test_graph_stages.py, not after it."""

from pathlib import Path

import torch
from conftest import TinyGraph
from dagster import materialize

from keepoff_dagster.definitions import build_definitions
from keepoff_dagster.resources import Compute


def test_stage1_trains_under_torchrun_launched_through_pipes(tiny_graph: TinyGraph, tmp_path: Path) -> None:
    lake, _, instance = tiny_graph.copy_as_built(tmp_path)
    defs = build_definitions(str(lake), compute=Compute(threads=2, training_preset="tiny", training_processes=2))
    stage1 = next(a for a in defs.assets if a.key.to_user_string() == "stage1_route_model")
    single = torch.load(lake / "assets" / "stage1_route_model.pt", weights_only=True)  # as the graph trained it, one process
    run = materialize([*defs.assets, *defs.asset_checks], selection=[stage1], resources=defs.resources, instance=instance)
    assert run.success
    ranks = torch.load(lake / "assets" / "stage1_route_model.pt", weights_only=True)
    assert ranks["config"]["ranks"] == 2
    assert {k: v.shape for k, v in ranks["state_dict"].items()} == {k: v.shape for k, v in single["state_dict"].items()}
    instance.dispose()
