"""`make demo`: materialise the whole graph into the local data lake and print what it measured.

Runs against a persistent Dagster instance (DAGSTER_HOME under the data lake), so the UI
shows the same runs: first every unpartitioned asset, then the per-sequence assets, one
run a sequence partition.
"""

from __future__ import annotations

import logging
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from dagster import (
    AssetKey,
    AssetsDefinition,
    DagsterEventType,
    DagsterInstance,
    Definitions,
    ExecuteInProcessResult,
    LoggerDefinition,
    colored_console_logger,
    logger,
)

from keepoff_dagster.definitions import build_definitions
from keepoff_dagster.formats.files import is_remote
from keepoff_dagster.records import latest_materialisation
from keepoff_dagster.report import Where, read_report, summary_lines
from keepoff_dagster.resources import DataLake, default_lake_root
from keepoff_dagster.resources.lake import LOGS
from keepoff_dagster.staleness import Lineage, Phase, RunPlan, phases, to_run, up_to_date

# The demo's one change to the assets' defaults: the feature comparison's cheap common budget, 5 epochs of the 0.5 s
# clips (the other lengths the same steps) for its three seeds, where the defaults train up to 20 (docs/audio.md).
DEMO_RUN_CONFIG = {"ops": {"audio_feature_comparison": {"config": {"epochs": 5}}}}
# Assets that nothing reads, run beside the path: in a process of their own at the lowest priority (its work in
# one-thread processes), started as soon as their phase has run, while the path goes on (the comparison's fifteen
# trainings would hold every later phase back).
BESIDE_THE_PATH = ("audio_feature_comparison",)
BESIDE_FLAG = "--beside"  # `python -m keepoff_dagster.demo --beside`: the process that runs them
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


class StepClock:
    """The pass's progress in steps (an asset for a partition): how many are done, which are planned, and how long
    each should take: as long as it took when it last ran (its STEP_SUCCESS), else as long as the same asset took
    for another partition in this pass; a step with neither is said to be untimed, not guessed."""

    def __init__(self, instance: DagsterInstance, lineage: Lineage) -> None:
        self.instance, self.lineage = instance, lineage
        self.started = time.perf_counter()
        self.done = 0
        self.planned: list[tuple[AssetKey, str | None]] = []  # the steps still to come, in order
        self.not_run = 0  # forecast steps that a later plan found not needed (held back by a failed check)
        self.measured: dict[AssetKey, list[float]] = {}  # this pass's step durations, by asset
        self._before: dict[tuple[AssetKey, str | None], float | None] = {}

    def previous_seconds(self, key: AssetKey, partition: str | None) -> float | None:
        """How long the step that made the asset's latest materialisation (this partition's, else any) took; None if
        it never ran."""
        if (key, partition) not in self._before:
            record = latest_materialisation(self.instance, key, partition) or latest_materialisation(self.instance, key, None)
            seconds = None
            if record is not None:
                step = self.lineage.definition[key].node_def.name
                for found in self.instance.get_records_for_run(record.run_id, of_type=DagsterEventType.STEP_SUCCESS).records:
                    entry = found.event_log_entry
                    if entry.step_key == step and entry.dagster_event is not None:
                        seconds = entry.dagster_event.event_specific_data.duration_ms / 1000
            self._before[(key, partition)] = seconds
        return self._before[(key, partition)]

    def expected_seconds(self, key: AssetKey, partition: str | None) -> float | None:
        """The step's last duration, else this pass's mean for the asset's other partitions; None if neither."""
        before = self.previous_seconds(key, partition)
        if before is not None:
            return before
        now = self.measured.get(key)
        return sum(now) / len(now) if now else None

    def left(self) -> tuple[float, int]:
        """(seconds the timed planned steps should take, how many planned steps have no timing at all)."""
        expected = [self.expected_seconds(*step) for step in self.planned]
        return sum(e for e in expected if e is not None), sum(e is None for e in expected)

    def line(self) -> str:
        """`[#####.....] 9/18 steps, 3 min 02 s, about 3 min left`: an estimate only of what was timed, and saying so
        (`about 41 s left for 21 of the 47 steps to go (26 never timed)`, `47 steps to go, never timed`)."""
        total = self.done + self.not_run + len(self.planned)
        filled = round(10 * (self.done + self.not_run) / max(total, 1))
        seconds, untimed = self.left()
        to_go = len(self.planned)
        if not to_go:
            rest = ""
        elif not untimed:
            rest = f", about {_minutes(seconds)} left"
        elif untimed < to_go:
            rest = f", about {_minutes(seconds)} left for {to_go - untimed} of the {to_go} steps to go ({untimed} never timed)"
        else:
            rest = f", {to_go} steps to go, never timed"
        spent = _minutes(time.perf_counter() - self.started)
        skipped = f" ({self.not_run} forecast not needed)" if self.not_run else ""
        return f"[{'#' * filled}{'.' * (10 - filled)}] {self.done + self.not_run}/{total} steps{skipped}, {spent}{rest}"

    def replan(self, steps: list[tuple[AssetKey, str | None]]) -> None:
        """The steps now still to come; those of the old plan missing from it are counted as not run."""
        self.not_run += sum(step not in steps for step in self.planned)
        self.planned = steps

    def step_done(self, key: AssetKey, partition: str | None, seconds: float) -> None:
        if (key, partition) in self.planned:
            self.planned.remove((key, partition))
        self.done += 1
        self.measured.setdefault(key, []).append(seconds)


def forecast(
    defs: Definitions,
    instance: DagsterInstance,
    lineage: Lineage,
    runs: list[tuple[Phase, str | None]],
    running: list[tuple[AssetKey, str | None]],
) -> list[tuple[AssetKey, str | None]]:
    """The steps that the runs to come (a phase and partition each) will likely take: what is not up to date now, and
    what reads a step that runs before it in this pass (`running`, the run now starting, to begin with)."""
    will_run = set(running)
    steps: list[tuple[AssetKey, str | None]] = []

    def reads_a_step(key: AssetKey, partition: str | None) -> bool:
        for parent in lineage.parents[key] & set(lineage.definition):
            if not lineage.partitioned(parent):
                found = (parent, None) in will_run
            else:  # the same partition's, or (fan-in) any partition's
                found = (parent, partition) in will_run if partition else any(k == parent for k, _ in will_run)
            if found:
                return True
        return False

    for phase, partition in runs:
        for key in [k for k in lineage.order if any(k in a.keys for a in phase.members)]:
            if reads_a_step(key, partition) or not up_to_date(defs, instance, key, partition, lineage):
                steps.append((key, partition))
                will_run.add((key, partition))
    return steps


def _minutes(seconds: float) -> str:
    return f"{int(seconds // 60)} min {int(seconds % 60):02d} s" if seconds >= 60 else f"{seconds:.0f} s"


def step_logger(on_step: Callable[[str, float], None]) -> LoggerDefinition:
    """A Dagster logger that hands each step's success (its step key and duration) to `on_step`, as the run goes."""

    class Steps(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            meta = getattr(record, "dagster_meta", None)
            event = meta.get("dagster_event") if isinstance(meta, dict) else None
            if event is not None and event.event_type == DagsterEventType.STEP_SUCCESS:
                on_step(event.step_key, event.event_specific_data.duration_ms / 1000)

    @logger(description="The demo's progress line: a line as each step of a run succeeds.")
    def steps(_init_context) -> logging.Logger:
        found = logging.Logger("keepoff.demo.steps", logging.DEBUG)
        found.addHandler(Steps())
        return found

    return steps


def materialise_graph(
    defs: Definitions,
    instance: DagsterInstance,
    run_config: dict | None = None,
    say: Callable[[str], None] = print,
    skip_up_to_date: bool = True,
    log: Path | None = None,
    leave: tuple[str, ...] = (),
    after_phase: Callable[[Phase], None] | None = None,
) -> list[tuple[str | None, ExecuteInProcessResult]]:
    """Every phase in order, one run of its job a phase (a run a sequence for per-sequence phases); stops at a failed
    step.

    Assets already up to date are not recomputed (see `up_to_date`). A failed blocking check
    stops what depends on it and is reported, but later phases still run. Each run is a run of the
    phase's named job (`Phase.job_name`), tagged with its phase (`PHASE_TAG`); `say` gets a line as
    each run starts, as each of its steps succeeds and as it ends (one for a run with nothing to
    do), with the progress in steps and an estimate of what is left from the steps' last durations;
    with `log` Dagster's own logs go to that file instead of the terminal. The assets named in
    `leave` (none of whose readers runs) are not materialised. `after_phase` is called with each phase of
    the whole graph once the pass has brought it up to date (leaving out `leave`).
    """
    runs: list[tuple[str | None, ExecuteInProcessResult]] = []
    lineage = Lineage(defs, run_config)
    every_phase = phases(defs, lineage)
    plan = [Phase(p.number, p.partitioned, [a for a in p.members if a.key.to_user_string() not in leave]) for p in every_phase]
    clock = StepClock(instance, lineage)
    where: dict[str, object] = {}  # the running run's phase and partition, for the step lines
    by_step = {a.node_def.name: key for key, a in lineage.definition.items()}

    def on_step(step: str, seconds: float) -> None:
        if step in by_step:  # an asset's step (a separate check's is not counted)
            clock.step_done(by_step[step], where["partition"], seconds)
            say(f"demo {clock.line()}: {where['phase']}{where['label']}: {step} done in {_minutes(seconds)}")

    runner = Definitions(  # the phases' jobs, with the step logger beside Dagster's console logger
        assets=defs.assets,
        asset_checks=defs.asset_checks,
        jobs=[p.job() for p in every_phase],
        resources=defs.resources,
        loggers={"console": colored_console_logger, "steps": step_logger(on_step)},
    )
    for number, phase in enumerate(plan):
        whole = every_phase[number]  # its job and name, whatever `leave` took out of it
        if not phase.members:
            if after_phase:
                after_phase(whole)
            continue
        sequences = lineage.sequences(instance)  # known once the catalogue has run (each run makes the lineage forget)
        keys = sequences if phase.partitioned else [None]
        plans = {  # a partition's run changes no other partition's plan: each computed once, as the phase starts
            key: to_run(defs, instance, phase.members, key, lineage) if skip_up_to_date else RunPlan(phase.members, [])
            for key in keys
        }
        now = [(k, key) for key in keys for k in lineage.order if any(k in a.keys for a in plans[key].to_run)]
        later = [(after, k) for after in plan[number + 1 :] for k in (sequences if after.partitioned else [None])]
        clock.replan(now + forecast(defs, instance, lineage, later, now))
        for key in keys:
            stale, blocked = plans[key].to_run, plans[key].blocked
            selected = [k for k in lineage.order if any(k in a.keys for a in stale)]
            label = f" [{key}]" if key else ""
            held = f"; {_names(blocked)} blocked by a failed check upstream" if blocked else ""
            if not stale:
                fresh = "up to date" if len(blocked) < len(phase.members) else "nothing to run"
                say(f"demo {clock.line()}: {whole.name}{label}: {fresh}{held}")
                continue
            nodes = {a.node_def.name for a in stale}
            ops = {k: v for k, v in (run_config or {}).get("ops", {}).items() if k in nodes}  # its own ops only
            began = time.perf_counter()
            where.update(phase=whole.name, label=label, partition=key)
            say(f"demo {clock.line()}: {whole.name}{label}: materialising {_names(stale)} ...")  # a long run shows what it is
            with dagster_logs_to(log):
                run = runner.resolve_job_def(whole.job_name).execute_in_process(
                    run_config={"ops": ops, "loggers": {"console": {}, "steps": {}}},
                    instance=instance,
                    partition_key=key,
                    asset_selection=selected,
                    tags={PHASE_TAG: whole.name},
                    raise_on_error=False,
                )
            runs.append((key, run))
            lineage.forget()  # the run wrote records: the next plan asks for them again
            failed = [e.check_name for e in run.get_asset_check_evaluations() if e.blocking and not e.passed]
            outcome = "materialised" if run.success else ("stopped by failed checks " + ", ".join(failed) if failed else "FAILED")
            say(f"demo {clock.line()}: {whole.name}{label}: {outcome} in {_minutes(time.perf_counter() - began)}{held}")
            if not run.success and not failed:
                return runs
        if after_phase:
            after_phase(whole)
    clock.replan([])
    say(f"demo {clock.line()}: done")
    return runs


def _names(assets: list[AssetsDefinition]) -> str:
    return ", ".join(a.key.to_user_string() for a in assets)


def peak_memory_line() -> str:
    """This pass's peak resident memory in the demo's process, where every run executes (issue 42 watches that it does not
    grow). The simulator's workers fork from a server of their own and are not counted: bench/simulator.py measures them."""
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB
    return f"peak resident memory of this pass: {peak_mib:.0f} MiB in the demo's process"


class BesideThePath:
    """The assets of `BESIDE_THE_PATH`, run by a process of their own (`BESIDE_FLAG`, one-thread work) that the pass
    starts once their phase has run, unless they are up to date in `instance` for `run_config`, and waits for at its
    end."""

    def __init__(
        self,
        defs: Definitions,
        say: Callable[[str], None],
        instance: DagsterInstance | None = None,
        run_config: dict | None = None,
    ) -> None:
        keys = {AssetKey.from_user_string(name) for name in BESIDE_THE_PATH}
        self.say, self.keys = say, keys & set(Lineage(defs).definition)
        self.defs, self.instance, self.run_config = defs, instance, run_config
        self.process: subprocess.Popen | None = None
        self.started = 0.0
        self.seen = False

    def after_phase(self, phase: Phase) -> None:
        """Start the process once the phase that holds them has run on the path (their parents are then made)."""
        members = [a for a in phase.members if a.keys & self.keys]
        if self.seen or not members:
            return
        self.seen = True
        if self.instance is not None:
            plan = to_run(self.defs, self.instance, members, None, Lineage(self.defs, self.run_config))
            if not plan.to_run:  # a pass with nothing changed starts no process
                state = "blocked by a failed check upstream" if plan.blocked else "up to date"
                self.say(f"demo: beside the path: {_names(members)} {state}")
                return
        # one-thread work at the lowest priority: the path's steps keep every core they use (their thread counts, and so
        # their figures, as without it) and it takes what they leave; beside a 2-thread step at equal priority, the
        # step's OpenMP threads waited on each other and the full-supervision reference took 7 minutes, not 1.7
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        command = ["nice", "-n", "19", sys.executable, "-m", "keepoff_dagster.demo", BESIDE_FLAG]
        self.process = subprocess.Popen(command, env=env)
        self.started = time.perf_counter()
        self.say(f"demo: {', '.join(sorted(k.to_user_string() for k in self.keys))} started beside the path")

    def wait(self) -> bool:
        """Wait for the process (if started); whether it succeeded."""
        if self.process is None:
            return True
        if self.process.poll() is None:
            self.say("demo: waiting for the assets beside the path ...")
        code = self.process.wait()
        self.say(f"demo: beside the path: {'done' if code == 0 else 'FAILED'} in {_minutes(time.perf_counter() - self.started)}")
        return code == 0


def main() -> int:
    beside = BESIDE_FLAG in sys.argv[1:]
    lake_root = default_lake_root()
    if is_remote(lake_root) and not os.environ.get("DAGSTER_HOME"):
        print(
            f"demo: the lake {lake_root} is on an object store: set DAGSTER_HOME to a folder with a dagster.yaml "
            "(deploy/dagster.postgres.yaml: the instance on PostgreSQL), docs/scale_out.md",
            file=sys.stderr,
        )
        return 2
    os.environ.setdefault("DAGSTER_HOME", str(DataLake(root=lake_root).dagster_home()))
    os.makedirs(os.environ["DAGSTER_HOME"], exist_ok=True)
    defs = build_definitions(lake_root)
    instance = DagsterInstance.get()
    run_config = demo_run_config(int(os.environ.get(SEED_ENV, "0")))
    lake = defs.resources["lake"]
    log = lake.local_path(LOGS, "demo.log")  # a remote lake: in the cache, sent there at the end
    log.parent.mkdir(parents=True, exist_ok=True)
    terminal = os.fdopen(os.dup(1), "w", buffering=1)  # progress lines reach it while Dagster's logs go to the log file
    if beside:  # the process that BesideThePath starts: only those assets, the rest left as the path made them
        leave = tuple(k.to_user_string() for k in Lineage(defs).order if k.to_user_string() not in BESIDE_THE_PATH)
        runs = materialise_graph(
            defs, instance, run_config, lambda line: print(f"beside: {line}", file=terminal), log=log, leave=leave
        )
        return 0 if all(run.success for _, run in runs) else 1
    with open(log, "a") as sink:
        sink.write(f"\n==== make demo, {time.strftime('%Y-%m-%d %H:%M:%S')} ====\n")

    def say(line: str) -> None:
        print(line, file=terminal)

    side = BesideThePath(defs, say, instance, run_config)
    runs = materialise_graph(defs, instance, run_config, say, log=log, leave=BESIDE_THE_PATH, after_phase=side.after_phase)
    side_ok = side.wait()
    lake.publish(LOGS)  # a remote lake: the pass's log sent there
    if not side_ok or any(
        not run.success and all(e.passed for e in run.get_asset_check_evaluations() if e.blocking) for _, run in runs
    ):
        print(
            f"demo: a step failed; its logs are in {lake.readable('logs', 'demo.log')} and the Dagster UI (make ui)",
            file=sys.stderr,
        )
        return 1
    where = Where(
        lake_root=lake_root,
        dagster_home=os.environ["DAGSTER_HOME"],
        ui_port=os.environ.get("UI_PORT", "3000"),
        assets=len(Lineage(defs).order),
        mlflow_ui=defs.resources["mlflow"].ui_address(),
        log=str(lake.readable(LOGS, "demo.log")),
    )
    for line in summary_lines(read_report(instance), where):  # read from the instance: the same after a no-op pass
        print(line)
    print(peak_memory_line())
    return 0


if __name__ == "__main__":
    sys.exit(main())
