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
    AssetsDefinition,
    DagsterInstance,
    DagsterRunStatus,
    Definitions,
    ExecuteInProcessResult,
    RunsFilter,
    materialize,
)

from keepoff_dagster.assets.partitions import sequence_partitions
from keepoff_dagster.definitions import build_definitions
from keepoff_dagster.report import Where, read_report, summary_lines
from keepoff_dagster.resources import default_lake_root
from keepoff_dagster.staleness import Lineage, Phase, RunPlan, phases, to_run

# The demo's one change to the assets' defaults: the feature comparison, when it runs (it is off the demo's path,
# below), trains one seed, not three (the README's three-seed figures come from the defaults).
DEMO_RUN_CONFIG = {"ops": {"audio_feature_comparison": {"config": {"seeds": [0]}}}}
# Assets the demo leaves to the UI: the feature comparison's five trainings took 2.5 of the demo's 18 minutes with ten
# drives, and every feature ties at 1.000 (README, "The audio terrain classifier"); nothing reads it.
OFF_THE_DEMO_PATH = ("audio_feature_comparison",)
SEED_ENV = "KEEPOFF_DEMO_SEED"  # `make demo SEED=1 LAKE=/tmp/other`: the same graph on a park the tuning never saw


def demo_run_config(seed: int) -> dict:
    """The demo's run config, simulating the preset (compute.training_preset: demo) with `seed` (0 unless told)."""
    ops = {**DEMO_RUN_CONFIG["ops"], "simulated_recordings": {"config": {"seed": seed}}}
    return {"ops": ops}


PHASE_TAG = "keepoff/phase"  # on every run the demo launches: the Runs page says which phase ran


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
    leave: tuple[str, ...] = (),
) -> list[tuple[str | None, ExecuteInProcessResult]]:
    """Every phase in order, one run a phase (a run a sequence for per-sequence phases); stops at a failed step.

    Assets already up to date are not recomputed (see `up_to_date`). A failed blocking check
    stops what depends on it and is reported, but later phases still run. Each run is tagged with
    its phase (`PHASE_TAG`); `say` gets a line as each run starts and as it ends (one for a run with
    nothing to do), with the progress; with `log` Dagster's own logs go to that file instead of the terminal.
    The assets named in `leave` (none of whose readers runs) are not materialised.
    """
    everything = [*(defs.assets or []), *(defs.asset_checks or [])]
    runs: list[tuple[str | None, ExecuteInProcessResult]] = []
    lineage = Lineage(defs)
    plan = [Phase(p.partitioned, [a for a in p.members if a.key.to_user_string() not in leave]) for p in phases(defs, lineage)]
    plan = [p for p in plan if p.members]
    started, done = time.perf_counter(), 0
    names = [phase.name for phase in plan]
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
            plan_for = to_run(defs, instance, members, key, lineage) if skip_up_to_date else RunPlan(members, [])
            stale, blocked = plan_for.to_run, plan_for.blocked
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
    run_config = demo_run_config(int(os.environ.get(SEED_ENV, "0")))
    log = defs.resources["lake"].local_path("logs", "demo.log")  # a remote lake: its local mirror
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as sink:
        sink.write(f"\n==== make demo, {time.strftime('%Y-%m-%d %H:%M:%S')} ====\n")
    runs = materialise_graph(defs, instance, run_config, lambda line: print(line, flush=True), log=log, leave=OFF_THE_DEMO_PATH)
    if any(not run.success and all(e.passed for e in run.get_asset_check_evaluations()) for _, run in runs):
        print(f"demo: a step failed; its logs are in {log} and the Dagster UI (make ui)", file=sys.stderr)
        return 1
    where = Where(
        lake_root=lake_root,
        dagster_home=os.environ["DAGSTER_HOME"],
        ui_port=os.environ.get("UI_PORT", "3000"),
        assets=len(Lineage(defs).order),
        mlflow_ui=defs.resources["mlflow"].ui_url,
        log=str(log),
    )
    for line in summary_lines(read_report(instance), where):  # read from the instance: the same after a no-op pass
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
