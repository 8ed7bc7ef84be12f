"""The code location: Definitions load (in-process, from workspace.yaml and from [tool.dg]); assets materialise."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pydantic
import pytest
from conftest import RUN_CONFIG, RecordedRun, TinyGraph
from dagster import AssetKey, DagsterInstance, materialize
from tiny_graph import COMPUTE

from keepoff_dagster import presets
from keepoff_dagster.assets import recording_catalogue
from keepoff_dagster.assets.radar import LabellingSettings
from keepoff_dagster.definitions import build_definitions, defs
from keepoff_dagster.resources import Compute
from keepoff_dagster.resources.tables import table_frame

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def test_definitions_resolve_every_job() -> None:
    jobs = {job.name for job in defs.resolve_all_job_defs()}
    assert {"catalogue_job", "everything_job"} <= jobs
    assert set(defs.resources or {}) >= {"lake", "io_manager", "model_io_manager", "dataset_io_manager", "mlflow", "compute"}
    graph = defs.resolve_asset_graph()
    assert all(graph.get(key).code_version for key in graph.get_all_asset_keys())


def test_every_asset_is_declared_with_the_versioning_decorator() -> None:
    """The data version is applied once, by `versioned_asset`: an asset declared with plain `@asset` would keep
    Dagster's default version, blind to a run's config; the staleness rule refuses it by name."""
    from dagster import asset

    from keepoff_dagster.assets.versions import settings_class

    for assets_def in defs.assets:
        settings_class(assets_def)  # raises for an asset the decorator did not make

    @asset
    def plain() -> int:
        return 1

    with pytest.raises(TypeError, match="plain is not declared with"):
        settings_class(plain)


def test_recording_catalogue_materialises_in_process(raw_area: Path) -> None:
    lake = raw_area.parent
    local_defs = build_definitions(str(lake))
    with DagsterInstance.ephemeral() as instance:
        result = materialize([recording_catalogue], resources=local_defs.resources, instance=instance)
        assert result.success
        catalogue = result.output_for_node("recording_catalogue")
        assert sorted(catalogue["recording_id"]) == ["seq-test", "seq-train", "session-0", "session-0", "session-0"]
        metadata = result.asset_materializations_for_node("recording_catalogue")[0].metadata
        assert metadata["sequences"].value == 2 and metadata["terrain_sessions"].value == 3
        assert "seq-train" in set(table_frame(metadata["catalogue"].value)["recording_id"])
    assert (lake / "assets" / "recording_catalogue.parquet").is_file()


def test_a_corrupt_sequence_fails_only_the_catalogue_check(raw_area: Path) -> None:
    (raw_area / "test" / "seq-test" / "sequence.json").write_text("{corrupt")
    local_defs = build_definitions(str(raw_area.parent))
    with DagsterInstance.ephemeral() as instance:
        result = materialize([recording_catalogue], resources=local_defs.resources, instance=instance)
        assert result.success  # the good sequence is catalogued and registered
        assert instance.get_dynamic_partitions("sequence") == ["seq-train"]
        (check,) = result.get_asset_check_evaluations()
        assert not check.passed and "seq-test" in check.description and "not valid JSON" in check.description
        metadata = result.asset_materializations_for_node("recording_catalogue")[0].metadata
        assert metadata["skipped"].value == 1 and "seq-test" in table_frame(metadata["skipped_recordings"].value)["path"][0]


def test_simulated_recordings_then_catalogue_on_the_tiny_preset(tiny_graph: TinyGraph) -> None:
    """The simulator follows the compute resource's preset when its own settings name none: the session's tiny graph
    (compute preset tiny; its simulated_recordings config names a seed and workers, no preset), read as it was built."""
    assert "preset" not in RUN_CONFIG["ops"]["simulated_recordings"]["config"] and COMPUTE.training_preset == "tiny"
    defs = tiny_graph.definitions()
    with tiny_graph.instance() as instance:
        runs = [RecordedRun(defs, instance, run_id, None) for key, run_id in tiny_graph.report["run_ids"] if key is None]
        (run,) = [run for run in runs if run.asset_materializations_for_node("simulated_recordings")]
        assert run.success
        metadata = run.asset_materializations_for_node("simulated_recordings")[0].metadata
    assert metadata["preset"].value == "tiny" and metadata["scans"].value > 0
    assert metadata["preview"].value.startswith("![preview")
    catalogue = pd.read_parquet(tiny_graph.as_built / "assets" / "recording_catalogue.parquet")
    assert set(catalogue["kind"]) == {"terrain_session", "sequence"}
    assert set(catalogue.loc[catalogue["kind"] == "sequence", "split"]) == {"train", "test"}
    assert (tiny_graph.as_built / "raw" / "preview.png").is_file()


@pytest.mark.parametrize(
    "command",
    [
        [str(BIN / "dagster"), "definitions", "validate", "-w", "workspace.yaml"],
        [str(BIN / "dg"), "check", "defs"],
    ],
    ids=["workspace.yaml", "tool.dg"],
)
def test_code_location_loads_from_the_command_line(command: list[str], tmp_path: Path) -> None:
    env = {**os.environ, "DAGSTER_HOME": str(tmp_path), "KEEPOFF_DATA_LAKE": str(tmp_path / "lake")}
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_executor_comes_from_the_environment(monkeypatch) -> None:
    from keepoff_dagster.definitions import executor_from_environment, forkserver_multiprocess_executor

    monkeypatch.delenv("KEEPOFF_EXECUTOR", raising=False)
    assert executor_from_environment() is forkserver_multiprocess_executor
    monkeypatch.setenv("KEEPOFF_EXECUTOR", "k8s")
    try:
        import dagster_k8s  # noqa: F401
    except ImportError:
        with pytest.raises(RuntimeError, match=r"dagster-k8s"):
            executor_from_environment()
    monkeypatch.setenv("KEEPOFF_EXECUTOR", "spark")
    with pytest.raises(ValueError, match="spark"):
        executor_from_environment()


def test_every_definition_says_what_it_is_in_a_line() -> None:
    graph = defs.resolve_asset_graph()
    assert not [k.to_user_string() for k in graph.get_all_asset_keys() if not graph.get(k).description]
    checks = [spec for a in defs.assets for spec in a.check_specs] + [s for c in defs.asset_checks for s in c.check_specs]
    assert checks and not [c.name for c in checks if not c.description]
    for definition in (*defs.jobs, *defs.sensors, *defs.schedules):
        assert definition.description, definition.name


@pytest.mark.parametrize("name", presets.NAMES)
def test_one_preset_sets_the_park_the_geometry_and_the_curriculum(name: str) -> None:
    """The simulated truth masks, the labelled scans and the training width all follow the one preset."""
    chosen = presets.get(name)
    simulated = presets.simulation(name).cartesian
    labelled = LabellingSettings().cartesian(Compute(training_preset=name).preset().geometry)
    assert simulated.width == labelled.width == chosen.geometry.width
    assert (simulated.short_range_resolution_m, simulated.long_range_resolution_m) == (
        labelled.resolution("short"),
        labelled.resolution("long"),
    )
    assert labelled.width % chosen.curriculum.train_width == 0  # the training width divides the stored one
    assert LabellingSettings(cart_width=128).cartesian(chosen.geometry).width == 128  # overridden on purpose


def test_an_unknown_preset_names_the_choices() -> None:
    with pytest.raises(ValueError, match="tiny, demo, paper"):
        presets.get("huge")


def test_each_dagster_config_is_built_from_its_domain_settings_and_a_run_value_reaches_its_place() -> None:
    """One source of each default: a config's fields take theirs from the domain dataclass (`assets.settings`), and a
    run's value lands at its place there; the CLI's route-map defaults are the same dataclass's."""
    from keepoff_dagster.assets.audio import ClassifierSettings, TrainingSettings
    from keepoff_dagster.assets.evaluation import EvaluationSettings
    from keepoff_dagster.assets.mapping import RouteMapSettings
    from keepoff_dagster.assets.settings import domain_of
    from keepoff_dagster.assets.trajectory import FusionSettings
    from keepoff_dagster.audio.config import TrainConfig
    from keepoff_dagster.cli import build_parser
    from keepoff_dagster.mapping.grid import RouteMapConfig
    from keepoff_dagster.radar.labels import LabelConfig
    from keepoff_dagster.segmentation.goals import Bars, Goals
    from keepoff_dagster.trajectory.fusion import FusionConfig

    defaults = {FusionSettings: FusionConfig(), LabellingSettings: LabelConfig(), RouteMapSettings: RouteMapConfig()}
    defaults |= {EvaluationSettings: Bars(), TrainingSettings: TrainConfig(), ClassifierSettings: TrainConfig()}
    for settings, domain in defaults.items():
        assert domain_of(settings()) == domain, settings.__name__
    assert FusionSettings.model_fields["gate_chi2"].default == FusionConfig().gate_chi2
    assert domain_of(TrainingSettings(width=5, augment_probability=0.0)).cnn.width == 5
    assert domain_of(ClassifierSettings(augment_tilt_db=1.5)).augment.tilt_db == 1.5
    assert domain_of(EvaluationSettings(short_iou_bound=0.3)).goals.iou == {**Goals().iou, "short": 0.3}
    assert domain_of(RouteMapSettings(long_resolution_m=2.0)).resolution_m == {**RouteMapConfig().resolution_m, "long": 2.0}
    with pytest.raises(pydantic.ValidationError):
        RouteMapSettings(probability_floor=0.7)  # the bounds travel with the place
    parsed = build_parser().parse_args(["route-map", "drive", "--out", "maps"])
    assert parsed.clamp == RouteMapConfig().clamp


def test_the_demo_phases_are_named_jobs_and_code_versions_carry_the_configuration() -> None:
    jobs = {job.name for job in defs.resolve_all_job_defs()}
    assert {"phase_1_raw_audio", "phase_3_training", "phase_5_training_evaluation", "phase_6_mapping_per_sequence"} <= jobs
    tiny = build_definitions(compute=Compute(training_preset="tiny"))
    versions = {a.key.to_user_string(): a.code_versions_by_key[a.key] for a in defs.assets}
    tiny_versions = {a.key.to_user_string(): a.code_versions_by_key[a.key] for a in tiny.assets}
    assert versions["stage1_route_model"].split("+")[0] == tiny_versions["stage1_route_model"].split("+")[0] == "8"
    assert versions["stage1_route_model"] != tiny_versions["stage1_route_model"]  # the preset is in the version
    assert versions["recording_catalogue"] == tiny_versions["recording_catalogue"]  # it reads no compute setting
    threads = build_definitions(compute=Compute(threads=1))
    assert {a.key: a.code_versions_by_key[a.key] for a in threads.assets} == {
        a.key: a.code_versions_by_key[a.key] for a in defs.assets
    }
    ranks = build_definitions(compute=Compute(training_processes=2))  # global batches twice the size: another model
    stage1 = AssetKey("stage1_route_model")
    assert versions["stage1_route_model"] != ranks.get_assets_def(stage1).code_versions_by_key[stage1]


def test_how_not_what_is_marked_on_the_settings_that_change_only_the_speed() -> None:
    """The staleness rule reads the mark on the field (`resources.compute.HOW_NOT_WHAT`), not a list of names."""
    from keepoff_dagster.assets.audio import ComparisonSettings
    from keepoff_dagster.assets.raw import SimulationSettings
    from keepoff_dagster.resources.compute import how_not_what
    from keepoff_dagster.staleness import resolved_config

    marked = {
        f"{kind.__name__}.{k}"
        for kind in (Compute, SimulationSettings, ComparisonSettings)
        for k, f in kind.model_fields.items()
        if how_not_what(f)
    }
    assert marked == {"Compute.device", "Compute.threads", "SimulationSettings.workers", "ComparisonSettings.workers"}
    for name, what, how in (("simulated_recordings", "seed", "workers"), ("audio_feature_comparison", "epochs", "workers")):
        asset = defs.get_assets_def(name)
        assert resolved_config(asset, {how: 1}) == resolved_config(asset, {how: 2})
        assert resolved_config(asset, {what: 1}) != resolved_config(asset, {what: 2})


def test_the_demos_memory_line_counts_what_its_process_has_touched() -> None:
    """`make demo` ends with its process's peak resident memory (issue 42): in MiB, at least an array just touched."""
    import re

    from keepoff_dagster.demo import peak_memory_line

    touched = np.ones(64 * 2**20, dtype=np.uint8)  # 64 MiB, every page written
    line = peak_memory_line()
    assert touched.sum() == 64 * 2**20
    (mib,) = re.fullmatch(r"peak resident memory of this pass: (\d+) MiB in the demo's process", line).groups()
    assert 64 <= int(mib) < 64 * 1024


def test_the_assets_beside_the_demos_path_start_once_in_a_process_of_their_own_on_one_thread(monkeypatch) -> None:
    """The comparison reads phase 1 and nothing reads it: started as that phase ends, once, one thread at the lowest
    priority (the path's steps keep their cores), then waited for."""
    from keepoff_dagster import demo
    from keepoff_dagster.staleness import phases

    started = []

    class FakeProcess:
        def __init__(self, command: list[str], env: dict[str, str]) -> None:
            started.append((command, env))

        def poll(self) -> int | None:
            return None

        def wait(self) -> int:
            return 0

    monkeypatch.setattr(demo.subprocess, "Popen", FakeProcess)
    lines: list[str] = []
    side = demo.BesideThePath(defs, lines.append)
    every = phases(defs)
    holding = [p.number for p in every if any(k.to_user_string() in demo.BESIDE_THE_PATH for a in p.members for k in a.keys)]
    for phase in every:
        side.after_phase(phase)
        assert len(started) == (phase.number >= holding[0])
    ((command, env),) = started
    assert command[:3] == ["nice", "-n", "19"] and command[-2:] == ["keepoff_dagster.demo", demo.BESIDE_FLAG]
    assert env["OMP_NUM_THREADS"] == "1"
    assert side.wait() and lines[-1].startswith("demo: beside the path: done in")
