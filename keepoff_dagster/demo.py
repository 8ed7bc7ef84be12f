"""`make demo`: materialise the whole graph into the local data lake and print what it measured.

Runs against a persistent Dagster instance (DAGSTER_HOME under the data lake), so the UI
shows the same runs: first every unpartitioned asset, then the per-sequence assets, one
run a sequence partition.
"""

from __future__ import annotations

import os
import sys

from dagster import AssetKey, DagsterInstance, materialize

from keepoff_dagster.assets.partitions import sequence_partitions
from keepoff_dagster.definitions import build_definitions
from keepoff_dagster.resources import default_lake_root

NOT_BUILT_YET = ("route segmentation, curriculum and evaluation (issue #6)",)
# The demo's one change to the assets' defaults: the feature comparison trains one seed, not three,
# to keep `make demo` inside its 20 minutes (the README's three-seed figures come from the defaults).
DEMO_RUN_CONFIG = {"ops": {"audio_feature_comparison": {"config": {"seeds": [0]}}}}


def _metadata(instance: DagsterInstance, key: str) -> dict:
    """The latest materialisation's metadata of an unpartitioned asset, as plain values."""
    event = instance.get_latest_materialization_event(AssetKey(key))
    return {k: v.value for k, v in event.asset_materialization.metadata.items()} if event else {}


def main() -> int:
    lake_root = default_lake_root()
    os.environ.setdefault("DAGSTER_HOME", os.path.join(lake_root, "dagster_home"))
    os.makedirs(os.environ["DAGSTER_HOME"], exist_ok=True)
    defs = build_definitions(lake_root)
    instance = DagsterInstance.get()
    graph = defs.resolve_asset_graph()
    assets = list(defs.assets or [])
    unpartitioned = [a for a in assets if a.partitions_def is None]
    partitioned = [a for a in assets if a.partitions_def is not None]
    result = materialize(
        [*unpartitioned, *(defs.asset_checks or [])], resources=defs.resources, instance=instance, run_config=DEMO_RUN_CONFIG
    )
    if not result.success:
        print("demo: the run failed; see the Dagster UI (make ui) for the failed step", file=sys.stderr)
        return 1
    keys = instance.get_dynamic_partitions(sequence_partitions.name)
    per_sequence: dict[str, dict[str, dict]] = {}
    for key in keys:
        run = materialize(
            [*partitioned, *unpartitioned], selection=partitioned, partition_key=key, resources=defs.resources, instance=instance
        )
        if not run.success:
            print(f"demo: the run for sequence {key} failed; see the Dagster UI", file=sys.stderr)
            return 1
        per_sequence[key] = {
            node: {k: v.value for k, v in events[0].metadata.items()}
            for node in ("traversal_terrain", "fused_trajectory", "labelled_radar_shards")
            if (events := run.asset_materializations_for_node(node))
        }
    simulated = _metadata(instance, "simulated_recordings")
    catalogue = result.output_for_node("recording_catalogue")
    classifier = _metadata(instance, "audio_terrain_classifier")
    comparison = _metadata(instance, "audio_feature_comparison")
    print(f"data lake:        {lake_root}")
    if simulated.get("simulated"):
        print(
            f"simulated:        preset {simulated['preset']}, seed {simulated['seed']}, {simulated['scans']} scans; "
            f"preview {lake_root}/raw/preview.png"
        )
    print(
        f"raw recordings:   {(catalogue['kind'] == 'terrain_session').sum()} terrain sessions, "
        f"{(catalogue['kind'] == 'sequence').sum()} sequences"
    )
    accuracy = classifier.get("test_accuracy", float("nan"))
    print(f"audio classifier: {classifier.get('feature')} CNN, held-out test accuracy {accuracy:.4f}")
    print(f"  MLflow run:     {classifier.get('mlflow_run')}")
    print(
        "audio features:   "
        + ", ".join(f"{k.removeprefix('accuracy_')} {v:.4f}" for k, v in comparison.items() if k.startswith("accuracy_"))
    )
    nan = float("nan")
    for key, found in per_sequence.items():
        audio, fused, shards = (found.get(n, {}) for n in ("traversal_terrain", "fused_trajectory", "labelled_radar_shards"))
        print(f"sequence {key}:")
        if "traversal_accuracy" in audio:
            print(
                f"  traversal audio accuracy {audio['traversal_accuracy']:.4f} "
                f"at {audio['ground_truth_points']} GPS epochs x wheels"
            )
        if "ate_smoothed_m" in fused:
            print(
                f"  ATE: GPS {fused['ate_gps_m']:.2f} m, VO {fused['ate_vo_from_true_start_m']:.2f} m (from the true start), "
                f"fused {fused['ate_smoothed_m']:.2f} m (x{fused['smoothed_over_best_single']:.2f} of the better)"
            )
        if shards:
            print(
                f"  labelled scans {shards['scans']} in {shards['shard_files']} shards; label precision route "
                f"{shards.get('route_precision', nan):.3f}, not route {shards.get('non_route_precision', nan):.3f}, "
                f"route coverage {shards.get('route_coverage', nan):.4f}"
            )
    print(
        f"Dagster instance: {os.environ['DAGSTER_HOME']} (open with `make ui`, http://127.0.0.1:3000; "
        f"{len(list(graph.get_all_asset_keys()))} assets)"
    )
    print("MLflow:           `make mlflow`, http://127.0.0.1:5000")
    print("difficulty:       `make bench` (bench/difficulty.py) measures the simulator's bounds")
    print("not built yet:")
    for stage in NOT_BUILT_YET:
        print(f"  - {stage}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
