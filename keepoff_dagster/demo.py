"""`make demo`: materialise the whole graph into the local data lake and print what it measured.

Runs against a persistent Dagster instance (DAGSTER_HOME under the data lake), so the UI
shows the same runs: first every unpartitioned asset, then the per-sequence assets, one
run a sequence partition.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from dagster import (
    AssetCheckKey,
    AssetKey,
    AssetRecordsFilter,
    AssetsDefinition,
    DagsterInstance,
    DagsterRunStatus,
    Definitions,
    EventLogRecord,
    ExecuteInProcessResult,
    RunsFilter,
    materialize,
)
from dagster._core.storage.asset_check_execution_record import AssetCheckExecutionRecordStatus  # no public import

from keepoff_dagster.assets.partitions import sequence_partitions
from keepoff_dagster.definitions import build_definitions
from keepoff_dagster.resources import default_lake_root
from keepoff_dagster.resources.tables import table_frame

# The demo's one change to the assets' defaults: the feature comparison trains one seed, not three,
# to keep `make demo` inside its 20 minutes (the README's three-seed figures come from the defaults).
DEMO_RUN_CONFIG = {"ops": {"audio_feature_comparison": {"config": {"seeds": [0]}}}}
SEED_ENV = "KEEPOFF_DEMO_SEED"  # `make demo SEED=1 LAKE=/tmp/other`: the same graph on a park the tuning never saw


def demo_run_config(seed: int) -> dict:
    """The demo's run config, simulating the demo preset with `seed` (0 unless told)."""
    ops = {**DEMO_RUN_CONFIG["ops"], "simulated_recordings": {"config": {"preset": "demo", "seed": seed}}}
    return {"ops": ops}


def _metadata(instance: DagsterInstance, key: str, partition: str | None = None) -> dict:
    """The latest materialisation's metadata of an asset (of one partition), as plain values."""
    record = _latest(instance, AssetKey(key), partition)
    return {k: v.value for k, v in record.asset_materialization.metadata.items()} if record else {}


def phases(defs: Definitions) -> list[tuple[bool, list[AssetsDefinition]]]:
    """The graph cut into runs: consecutive layers of unpartitioned or per-sequence assets, in dependency order.

    Even phases hold unpartitioned assets, odd ones per-sequence assets; an asset takes the first
    phase of its kind at or after its parents' latest.
    """
    graph = defs.resolve_asset_graph()
    by_key = {key: a for a in defs.assets or [] for key in a.keys}
    phase: dict = {}
    for key in graph.toposorted_asset_keys:
        partitioned = int(by_key[key].partitions_def is not None)
        latest = max((phase[p] for p in graph.get(key).parent_keys if p in by_key), default=0)
        phase[key] = latest + (latest % 2 != partitioned)
    out: list[tuple[bool, list[AssetsDefinition]]] = []
    for number in range(max(phase.values()) + 1):
        members = list({id(by_key[k]): by_key[k] for k, p in phase.items() if p == number}.values())
        if members:
            out.append((number % 2 == 1, members))
    return out


def _latest(instance: DagsterInstance, key: AssetKey, partition: str | None) -> EventLogRecord | None:
    records = instance.fetch_materializations(
        AssetRecordsFilter(asset_key=key, asset_partitions=[partition] if partition else None), limit=1
    ).records
    return records[0] if records else None


def up_to_date(defs: Definitions, instance: DagsterInstance, key: AssetKey, partition: str | None) -> bool:
    """Materialised with the current code version, and after the latest materialisation of every parent it reads.

    A parent with the same partitioning counts for the same partition; a per-sequence parent of
    an unpartitioned asset counts for all its partitions (fan-in). Code versions are what make a
    change stale: bump an asset's code_version when its logic changes.
    """
    graph = defs.resolve_asset_graph()
    node = graph.get(key)
    record = _latest(instance, key, partition)
    if record is None or record.asset_materialization.tags.get("dagster/code_version") != node.code_version:
        return False
    for parent in node.parent_keys:
        parent_partitioned = graph.get(parent).partitions_def is not None
        keys = (
            [partition]
            if parent_partitioned and partition
            else (instance.get_dynamic_partitions(sequence_partitions.name) if parent_partitioned else [None])
        )
        for parent_key in keys:
            latest = _latest(instance, parent, parent_key)
            if latest is not None and latest.storage_id > record.storage_id:
                return False
    return True


def _to_run(
    defs: Definitions, instance: DagsterInstance, members: list[AssetsDefinition], key: str | None
) -> tuple[list[AssetsDefinition], list[AssetsDefinition]]:
    """(to run, blocked): the phase's assets that are not up to date, with what depends on them in the phase and the
    checked parents of those; and those held back because an up-to-date parent's blocking check failed, or because
    a parent of an earlier phase was never materialised (held back there).

    A checked parent is re-run with its child so that its blocking check gates the child again.
    """
    graph = defs.resolve_asset_graph()
    chosen: dict[AssetKey, AssetsDefinition] = {}
    blocked: list[AssetsDefinition] = []
    by_key = {k: a for a in members for k in a.keys}
    for k in graph.toposorted_asset_keys:
        if k not in by_key:
            continue
        parents_chosen = any(p in chosen for p in graph.get(k).parent_keys)
        if parents_chosen or not up_to_date(defs, instance, k, key):
            chosen[k] = by_key[k]
    for k in list(chosen):
        for parent in graph.get(k).parent_keys:
            parent_key = key if graph.get(parent).partitions_def is not None else None
            if parent not in by_key and _latest(instance, parent, parent_key) is None:
                chosen.pop(k)  # never materialised: an earlier phase held it back (a failed blocking check), so this too
                blocked.append(by_key[k])
                break
            if parent not in by_key or not _check_keys(defs, parent):
                continue
            if parent not in chosen and key is None and _latest_check_failed(defs, instance, parent):
                chosen.pop(k)  # its up-to-date parent's blocking check failed: it stays blocked until the parent changes
                blocked.append(by_key[k])
                break
            chosen[parent] = by_key[parent]
    return list({id(a): a for a in chosen.values()}.values()), blocked


def _check_keys(defs: Definitions, key: AssetKey) -> list[AssetCheckKey]:
    """The checks on an asset: its own check specs and separate @asset_check definitions."""
    specs = [*(s for a in defs.assets or [] for s in a.check_specs), *(s for c in defs.asset_checks or [] for s in c.check_specs)]
    return [s.key for s in specs if s.asset_key == key]


def _latest_check_failed(defs: Definitions, instance: DagsterInstance, key: AssetKey) -> bool:
    latest = instance.event_log_storage.get_latest_asset_check_execution_by_key(_check_keys(defs, key))
    return any(record.status == AssetCheckExecutionRecordStatus.FAILED for record in latest.values())


def stale_assets(defs: Definitions, instance: DagsterInstance) -> list[AssetsDefinition]:
    """What a pass of `materialise_graph` would recompute, for any partition, in phase order."""
    out: list[AssetsDefinition] = []
    for partitioned, members in phases(defs):
        keys = instance.get_dynamic_partitions(sequence_partitions.name) if partitioned else [None]
        for key in keys:
            out += [a for a in _to_run(defs, instance, members, key)[0] if a not in out]
    return out


PHASE_TAG = "keepoff/phase"  # on every run the demo launches: the Runs page says which phase ran


def phase_name(members: list[AssetsDefinition], partitioned: bool) -> str:
    """A phase named by its asset groups in graph order, e.g. `raw + audio` or `audio + trajectory + radar, per sequence`."""
    groups = list(dict.fromkeys(a.group_names_by_key[k] for a in members for k in a.keys))
    return " + ".join(groups) + (", per sequence" if partitioned else "")


@contextmanager
def dagster_logs_to(log: Path | None) -> Iterator[None]:
    """Send everything written to stdout and stderr (Dagster's console logs, worker processes') to `log` meanwhile.

    File-descriptor level, so subprocesses (the simulator's pool, torchrun) are caught too. None: leave them be.
    """
    if log is None:
        yield
        return
    log.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(log, "a") as sink:
        os.dup2(sink.fileno(), 1)
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            for fd, original in zip((1, 2), saved, strict=True):
                os.dup2(original, fd)
                os.close(original)


def _progress(done: int, total: int, started: float, left_s: float | None) -> str:
    """`[#####.....] 9/18 runs, 3 min 02 s, up to about 3 min left` (up to: runs found up to date take no time)."""
    filled = round(10 * done / max(total, 1))
    left = "" if left_s is None or done == total else f", up to about {_minutes(left_s)} left"
    return f"[{'#' * filled}{'.' * (10 - filled)}] {done}/{total} runs, {_minutes(time.perf_counter() - started)}{left}"


def _previous_seconds(instance: DagsterInstance, phase: str, key: str | None) -> float | None:
    """How long the last run of this phase (and partition) took, from the instance's run records; None if none ran."""
    tags = {PHASE_TAG: phase, **({"dagster/partition": key} if key else {})}
    finished = [DagsterRunStatus.SUCCESS, DagsterRunStatus.FAILURE]  # a run stopped by a failed check took its time too
    records = instance.get_run_records(RunsFilter(tags=tags, statuses=finished), limit=1)
    if not records or records[0].start_time is None or records[0].end_time is None:
        return None
    return records[0].end_time - records[0].start_time


def _minutes(seconds: float) -> str:
    return f"{int(seconds // 60)} min {int(seconds % 60):02d} s" if seconds >= 60 else f"{seconds:.0f} s"


def materialise_graph(
    defs: Definitions,
    instance: DagsterInstance,
    run_config: dict | None = None,
    say: Callable[[str], None] = print,
    skip_up_to_date: bool = True,
    log: Path | None = None,
) -> list[tuple[str | None, ExecuteInProcessResult]]:
    """Every phase in order, one run a phase (a run a sequence for per-sequence phases); stops at a failed step.

    Assets already up to date are not recomputed (see `up_to_date`). A failed blocking check
    stops what depends on it and is reported, but later phases still run. Each run is tagged with
    its phase (`PHASE_TAG`); `say` gets a line as each run starts and as it ends (one for a run with
    nothing to do), with the progress; with `log` Dagster's own logs go to that file instead of the terminal.
    """
    everything = [*(defs.assets or []), *(defs.asset_checks or [])]
    runs: list[tuple[str | None, ExecuteInProcessResult]] = []
    plan, started, done = phases(defs), time.perf_counter(), 0
    names = [phase_name(members, partitioned) for partitioned, members in plan]
    history: dict[tuple[str, str | None], float | None] = {}  # the previous pass's durations, looked up once each
    durations: list[float] = []  # this pass's runs that did work, after the first (which holds the simulation)

    def progress(finished: int | None = None) -> str:
        """The bar over every run (the partitions are known once the catalogue has run) and an estimate of what is
        left: each run to come as long as it took last time, or, never run, as long as this pass's mean run."""
        finished = done if finished is None else finished
        sequences = instance.get_dynamic_partitions(sequence_partitions.name)
        schedule = [(name, key) for name, (p, _) in zip(names, plan, strict=True) for key in (sequences if p else [None])]
        for run in schedule[finished:]:
            if run not in history:
                history[run] = _previous_seconds(instance, *run)
        before = [history[run] for run in schedule[finished:]]
        known = [b for b in before if b is not None]
        mean = sum(durations) / len(durations) if durations else 0.0
        left = sum(known) + mean * (len(before) - len(known)) if known or durations else None
        return _progress(finished, len(schedule), started, left)

    for name, (partitioned, members) in zip(names, plan, strict=True):
        keys = instance.get_dynamic_partitions(sequence_partitions.name) if partitioned else [None]
        for key in keys:
            done += 1
            stale, blocked = _to_run(defs, instance, members, key) if skip_up_to_date else (members, [])
            where = f" [{key}]" if key else ""
            held = f"; {_names(blocked)} blocked by a failed check upstream" if blocked else ""
            if not stale:
                fresh = "up to date" if len(blocked) < len(members) else "nothing to run"
                say(f"demo {progress()}: {name}{where}: {fresh}{held}")
                continue
            nodes = {a.node_def.name for a in stale}
            ops = {k: v for k, v in (run_config or {}).get("ops", {}).items() if k in nodes}  # its own ops only
            began = time.perf_counter()
            say(f"demo {progress(done - 1)}: {name}{where}: materialising {_names(stale)} ...")  # a long run shows what it is
            with dagster_logs_to(log):
                run = materialize(
                    everything,
                    selection=stale,
                    partition_key=key,
                    resources=defs.resources,
                    instance=instance,
                    run_config={"ops": ops},
                    tags={PHASE_TAG: name},
                    raise_on_error=False,
                )
            runs.append((key, run))
            if done > 1:
                durations.append(time.perf_counter() - began)
            failed = [e.check_name for e in run.get_asset_check_evaluations() if not e.passed]
            outcome = "materialised" if run.success else ("stopped by failed checks " + ", ".join(failed) if failed else "FAILED")
            say(f"demo {progress()}: {name}{where}: {outcome} in {_minutes(time.perf_counter() - began)}{held}")
            if not run.success and not failed:
                return runs
    say(f"demo {progress()}: done")
    return runs


def _names(assets: list[AssetsDefinition]) -> str:
    return ", ".join(a.key.to_user_string() for a in assets)


def main() -> int:
    lake_root = default_lake_root()
    os.environ.setdefault("DAGSTER_HOME", os.path.join(lake_root, "dagster_home"))
    os.makedirs(os.environ["DAGSTER_HOME"], exist_ok=True)
    defs = build_definitions(lake_root)
    instance = DagsterInstance.get()
    graph = defs.resolve_asset_graph()
    run_config = demo_run_config(int(os.environ.get(SEED_ENV, "0")))
    log = defs.resources["lake"].local_path("logs", "demo.log")  # a remote lake: its local mirror
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as sink:
        sink.write(f"\n==== make demo, {time.strftime('%Y-%m-%d %H:%M:%S')} ====\n")
    runs = materialise_graph(defs, instance, run_config, lambda line: print(line, flush=True), log=log)
    if any(not run.success and all(e.passed for e in run.get_asset_check_evaluations()) for _, run in runs):
        print(f"demo: a step failed; its logs are in {log} and the Dagster UI (make ui)", file=sys.stderr)
        return 1
    # The summary is read from the instance, so a pass that recomputed nothing prints the same one.
    per_sequence = {
        key: {node: _metadata(instance, node, key) for node in ("traversal_terrain", "fused_trajectory", "labelled_radar_shards")}
        for key in instance.get_dynamic_partitions(sequence_partitions.name)
    }
    simulated = _metadata(instance, "simulated_recordings")
    catalogue = _metadata(instance, "recording_catalogue")
    classifier = _metadata(instance, "audio_terrain_classifier")
    comparison = _metadata(instance, "audio_feature_comparison")
    print(f"data lake:        {lake_root}")
    if simulated.get("simulated"):
        print(
            f"simulated:        preset {simulated['preset']}, seed {simulated['seed']}, {simulated['scans']} scans; "
            f"preview {lake_root}/raw/preview.png"
        )
    print(f"raw recordings:   {catalogue.get('terrain_sessions')} terrain sessions, {catalogue.get('sequences')} sequences")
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
                f"at {audio['ground_truth_points']} GPS epochs x wheels, ECE {audio.get('traversal_ece', nan):.4f}"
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
        f"Dagster instance: {os.environ['DAGSTER_HOME']} "
        f"(open with `make ui`, http://127.0.0.1:{os.environ.get('UI_PORT', '3000')}; "
        f"{len(list(graph.get_all_asset_keys()))} assets)"
    )
    print(f"MLflow:           `make mlflow`, {defs.resources['mlflow'].ui_url}")
    print("difficulty:       `make bench` (bench/difficulty.py) measures the simulator's bounds")
    print(f"Dagster's logs:   {log}")
    evaluation = _metadata(instance, "route_segmentation_evaluation")
    if evaluation:
        print(f"route segmentation on {evaluation['test_scans']} hand-labelled test scans (unseen places):")
        print(table_frame(evaluation["evaluation"]).to_markdown(index=False, floatfmt=".3f"))
        if "goals" in evaluation:
            print("goals of the registered (stage-2) model:")
            print(table_frame(evaluation["goals"]).to_markdown(index=False, floatfmt=".3f"))
        print(f"  MLflow run:     {evaluation['mlflow_run']}")
    registered = _metadata(instance, "registered_route_model")
    if registered:
        print(f"registered model: {registered['uri']} (version {registered['version']})")
    elif evaluation:
        print("registered model: none; the stage-2 goals check (stage2_route_iou_above_bound) did not pass")
    maps = {key: _metadata(instance, "route_map", key) for key in instance.get_dynamic_partitions(sequence_partitions.name)}
    for key, found in maps.items():
        if "fused_route_iou" in found:
            print(
                f"route map {key}: route IoU fused {found['fused_route_iou']:.3f}, single scans "
                f"{found['single_scan_route_iou']:.3f}; {found['map']}"
            )
    if not any(maps.values()):
        print("route maps:       none; they wait on a registered model (keepoff route-map maps a drive with any model)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
