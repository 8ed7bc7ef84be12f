"""Which assets a pass over the graph must recompute, from the instance's records, on public Dagster APIs.

An asset (of a partition) is up to date when its latest materialisation carries its current
code version, ran with the configuration the pass would give it, and came after the latest
materialisation of every parent it reads. Configuration takes part twice, by one rule (what an
asset computes from is part of its version): the deployment's (each asset's config defaults and
the settings of the non-storage resources it uses, such as the preset and seed of `compute`) is
folded into its code version (`versioned_by_configuration`), so the UI's stale markers see it too;
a run's own config (`make demo SEED=1`, the launchpad) is compared with the config recorded in the
run that made the latest materialisation. Settings marked as saying how to compute, not what
(`resources.compute.HOW_NOT_WHAT`: worker processes, threads, device), take no part. The graph is
cut into phases, runs of unpartitioned or per-sequence assets in dependency order, so a pass
materialises it run by run (`demo.materialise_graph`). A child of an up-to-date asset whose
blocking check failed is held back, not recomputed, until that parent changes.
"""

from __future__ import annotations

import graphlib
import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, NamedTuple

from dagster import (
    AssetCheckKey,
    AssetChecksDefinition,
    AssetKey,
    AssetsDefinition,
    AssetSelection,
    DagsterInstance,
    Definitions,
    EventLogRecord,
    define_asset_job,
)

from keepoff_dagster.assets.partitions import sequence_partitions
from keepoff_dagster.assets.versions import settings_class
from keepoff_dagster.records import latest_check_evaluation, latest_materialisation
from keepoff_dagster.resources.compute import SETTINGS_READ, how_not_what

STORAGE = frozenset({"lake", "mlflow", "io_manager", "model_io_manager", "dataset_io_manager"})  # where, not what


def resolved_config(asset: AssetsDefinition, given: dict[str, Any] | None) -> dict[str, Any]:
    """The asset's config as a run with `given` (its ops entry's "config") resolves it: every field, defaults filled
    in, less the how-not-what settings."""
    cls = settings_class(asset)
    if cls is None:
        return {}
    what = {k for k, field in cls.model_fields.items() if not how_not_what(field)}
    return {k: v for k, v in cls(**(given or {})).model_dump(mode="json").items() if k in what}


def deployment_configuration(asset: AssetsDefinition, resources: dict[str, Any]) -> dict[str, Any]:
    """What the deployment decides that the asset computes from: its config defaults and the settings of the
    non-storage resources it uses (only those its `SETTINGS_READ` metadata names, when it names them)."""
    named = next((spec.metadata.get(SETTINGS_READ) for spec in asset.specs if SETTINGS_READ in spec.metadata), None)
    used = {}
    for key in sorted(asset.required_resource_keys - STORAGE):
        resource = resources.get(key)
        if hasattr(resource, "model_dump"):
            what = {k for k, field in type(resource).model_fields.items() if not how_not_what(field)}
            settings = resource.model_dump(mode="json").items()
            used[key] = {k: v for k, v in settings if k in what and (named is None or f"{key}.{k}" in named)}
    return {"defaults": resolved_config(asset, {}), "resources": used}


def digest(value: object) -> str:
    """A short, stable hash of a JSON-able value."""
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:10]


def versioned_by_configuration(
    assets: Sequence[AssetsDefinition | AssetChecksDefinition], resources: dict[str, Any]
) -> list[AssetsDefinition | AssetChecksDefinition]:
    """Each asset with its code version `<declared>+<hash of its deployment configuration>`: a changed default,
    preset or seed makes the asset stale (in the UI as in `make demo`), as a code change does."""
    out = []
    for asset in assets:
        if isinstance(asset, AssetChecksDefinition) or not isinstance(asset, AssetsDefinition):
            out.append(asset)
            continue
        tag = digest(deployment_configuration(asset, resources))
        out.append(asset.map_asset_specs(lambda spec, t=tag: spec.replace_attributes(code_version=f"{spec.code_version}+{t}")))
    return out


class Lineage:
    """The graph as its asset specs declare it: each asset's parents, code version, definition and blocking checks."""

    def __init__(self, defs: Definitions, run_config: dict | None = None) -> None:
        self.defs = defs
        self.run_config = run_config or {}
        self._run_configs: dict[str, dict] = {}
        self._latest: dict[tuple[AssetKey, str | None], EventLogRecord | None] = {}
        self._sequences: list[str] | None = None
        specs = defs.resolve_all_asset_specs()
        self.parents = {s.key: frozenset(dep.asset_key for dep in s.deps) for s in specs}
        self.code_version = {s.key: s.code_version for s in specs}
        self.definition = {key: a for a in defs.assets or [] if isinstance(a, AssetsDefinition) for key in a.keys}
        check_specs = [
            *(s for a in self.definition.values() for s in a.check_specs),
            *(s for c in defs.asset_checks or [] for s in c.check_specs),
        ]
        self.checks: dict[AssetKey, list[AssetCheckKey]] = {}  # the blocking checks: a non-blocking one holds back nothing
        for spec in check_specs:
            if spec.blocking:
                self.checks.setdefault(spec.asset_key, []).append(spec.key)

    @cached_property
    def order(self) -> list[AssetKey]:
        """Every asset in dependency order: level by level, each level sorted by key."""
        sorter = graphlib.TopologicalSorter({key: set(parents) & set(self.parents) for key, parents in self.parents.items()})
        sorter.prepare()
        order: list[AssetKey] = []
        while sorter.is_active():
            level = sorted(sorter.get_ready(), key=lambda key: key.to_user_string())
            order += level
            sorter.done(*level)
        return order

    def partitioned(self, key: AssetKey) -> bool:
        return self.definition[key].partitions_def is not None

    def resolved(self, key: AssetKey, run_config: dict) -> dict[str, Any]:
        """The asset's config as a run with `run_config` resolves it (`resolved_config` of its ops entry)."""
        asset = self.definition[key]
        return resolved_config(asset, ((run_config.get("ops") or {}).get(asset.node_def.name, {}).get("config")))

    @cached_property
    def _wanted(self) -> dict[AssetKey, dict[str, Any]]:
        """Each asset's config as the pass's run config resolves it: worked out once a pass."""
        return {key: self.resolved(key, self.run_config) for key in self.definition}

    def latest(self, instance: DagsterInstance, key: AssetKey, partition: str | None) -> EventLogRecord | None:
        """The asset's latest materialisation (of the partition), asked of the instance once until `forget`: planning a
        pass asks for the same records many times (every asset's parents, every phase's forecast), between runs."""
        if (key, partition) not in self._latest:
            self._latest[key, partition] = latest_materialisation(instance, key, partition)
        return self._latest[key, partition]

    def sequences(self, instance: DagsterInstance) -> list[str]:
        """The sequence partitions, asked once until `forget`."""
        if self._sequences is None:
            self._sequences = instance.get_dynamic_partitions(sequence_partitions.name)
        return self._sequences

    def forget(self) -> None:
        """After a run: what it materialised (and the partitions a catalogue added) is asked of the instance again."""
        self._latest.clear()
        self._sequences = None

    def config_changed(self, instance: DagsterInstance, key: AssetKey, record: EventLogRecord) -> bool:
        """Whether the run that made `record` gave the asset another config than the pass's run config gives it."""
        if record.run_id not in self._run_configs:
            run = instance.get_run_by_id(record.run_id)
            self._run_configs[record.run_id] = run.run_config if run is not None else {}
        return self.resolved(key, self._run_configs[record.run_id]) != self._wanted[key]


class Phase(NamedTuple):
    """One run's worth of the graph: unpartitioned assets, or per-sequence ones (a run a sequence); numbered from 1."""

    number: int
    partitioned: bool
    members: list[AssetsDefinition]

    @property
    def groups(self) -> list[str]:
        return list(dict.fromkeys(a.group_names_by_key[k] for a in self.members for k in a.keys))

    @property
    def name(self) -> str:
        """Its asset groups in graph order, e.g. `raw + audio` or `audio + trajectory + radar, per sequence`."""
        return " + ".join(self.groups) + (", per sequence" if self.partitioned else "")

    @property
    def job_name(self) -> str:
        """Its job's name, which the run list shows: e.g. `phase_1_raw_audio`, `phase_2_trajectory_audio_radar_per_sequence`."""
        return "_".join(["phase", str(self.number), *self.groups, *(["per_sequence"] if self.partitioned else [])])

    def job(self) -> Any:  # define_asset_job's return type has no public name
        """The phase as a named asset job (each run of it materialises the phase's stale assets only)."""
        return define_asset_job(
            self.job_name,
            selection=AssetSelection.assets(*self.members),
            description=f"The demo's phase {self.number}: {self.name}.",
        )


@dataclass(frozen=True)
class RunPlan:
    """What a phase's run materialises for one partition, and what it holds back behind a failed check upstream."""

    to_run: list[AssetsDefinition]
    blocked: list[AssetsDefinition]


def phases(defs: Definitions, lineage: Lineage | None = None) -> list[Phase]:
    """The graph cut into runs: consecutive layers of unpartitioned or per-sequence assets, in dependency order.

    Even layers hold unpartitioned assets, odd ones per-sequence assets; an asset takes the first
    layer of its kind at or after its parents' latest.
    """
    lineage = lineage or Lineage(defs)
    layer: dict[AssetKey, int] = {}
    for key in lineage.order:
        partitioned = int(lineage.partitioned(key))
        latest = max((layer[p] for p in lineage.parents[key] if p in layer), default=0)
        layer[key] = latest + (latest % 2 != partitioned)
    out: list[Phase] = []
    for number in range(max(layer.values()) + 1):
        members = list({id(lineage.definition[k]): lineage.definition[k] for k, n in layer.items() if n == number}.values())
        if members:
            out.append(Phase(len(out) + 1, number % 2 == 1, members))
    return out


def up_to_date(
    defs: Definitions,
    instance: DagsterInstance,
    key: AssetKey,
    partition: str | None,
    lineage: Lineage | None = None,
) -> bool:
    """Materialised with the current code version and with the config the pass's run config (the lineage's) gives
    it, and after the latest materialisation of every parent it reads.

    A parent with the same partitioning counts for the same partition; a per-sequence parent of
    an unpartitioned asset counts for all its partitions (fan-in). Code versions are what make a
    change stale: bump an asset's code_version when its logic changes.
    """
    lineage = lineage or Lineage(defs)
    record = lineage.latest(instance, key, partition)
    if record is None or record.asset_materialization.tags.get("dagster/code_version") != lineage.code_version[key]:
        return False
    if lineage.config_changed(instance, key, record):
        return False
    for parent in lineage.parents[key]:
        if parent not in lineage.definition:
            continue
        keys = ([partition] if partition else lineage.sequences(instance)) if lineage.partitioned(parent) else [None]
        for parent_key in keys:
            latest = lineage.latest(instance, parent, parent_key)
            if latest is not None and latest.storage_id > record.storage_id:
                return False
    return True


def latest_check_failed(lineage: Lineage, instance: DagsterInstance, key: AssetKey) -> bool:
    """Whether the latest evaluation of any blocking check on the asset failed."""
    for check in lineage.checks.get(key, []):
        evaluation, _ = latest_check_evaluation(instance, check)
        if evaluation is not None and not evaluation.passed:
            return True
    return False


def to_run(
    defs: Definitions,
    instance: DagsterInstance,
    members: list[AssetsDefinition],
    partition: str | None,
    lineage: Lineage | None = None,
) -> RunPlan:
    """The phase's assets that are not up to date, with what depends on them in the phase and the checked parents of
    those; and those held back because an up-to-date parent's blocking check failed, or because a parent of an
    earlier phase was never materialised (held back there).

    Per sequence, a checked parent is re-run with its child so that its blocking check gates the
    child's partition again (check results are not looked up per partition), and then so is
    everything else in the phase that reads it (else a sibling would be stale after the run, and the
    next pass would recompute again). Unpartitioned, an up-to-date checked parent is not re-run: its
    latest check result stands, passed (nothing to redo) or failed (the child is held back).
    """
    lineage = lineage or Lineage(defs)
    chosen: dict[AssetKey, AssetsDefinition] = {}
    blocked: dict[AssetKey, AssetsDefinition] = {}
    by_key = {k: a for a in members for k in a.keys}
    fresh = {k: up_to_date(defs, instance, k, partition, lineage) for k in lineage.order if k in by_key}
    while True:  # until no checked parent or reader is added: at most as many rounds as the phase has assets
        before = (set(chosen), set(blocked))
        for k in lineage.order:
            if k in by_key and k not in blocked and (any(p in chosen for p in lineage.parents[k]) or not fresh[k]):
                chosen[k] = by_key[k]
        for k in [k for k in lineage.order if k in chosen]:
            for parent in sorted(lineage.parents[k], key=lambda key: key.to_user_string()):
                parent_partition = partition if parent in lineage.definition and lineage.partitioned(parent) else None
                if parent not in by_key and lineage.latest(instance, parent, parent_partition) is None:
                    blocked[k] = chosen.pop(k)  # never materialised: an earlier phase held it back, so this too
                    break
                if parent not in by_key or not lineage.checks.get(parent) or parent in chosen:
                    continue
                if partition is None:  # an up-to-date parent's latest check result stands: blocked, or nothing to redo
                    if latest_check_failed(lineage, instance, parent):
                        blocked[k] = chosen.pop(k)  # its up-to-date parent's blocking check failed: blocked until it changes
                        break
                    continue
                chosen[parent] = by_key[parent]  # per sequence: re-run, so that its check gates this partition again
        if (set(chosen), set(blocked)) == before:
            break
    return RunPlan(list({id(a): a for a in chosen.values()}.values()), list({id(a): a for a in blocked.values()}.values()))


def stale_assets(defs: Definitions, instance: DagsterInstance, run_config: dict | None = None) -> list[AssetsDefinition]:
    """What a pass over the graph with `run_config` would recompute, for any partition, in phase order."""
    lineage = Lineage(defs, run_config)
    out: list[AssetsDefinition] = []
    for phase in phases(defs, lineage):
        keys = lineage.sequences(instance) if phase.partitioned else [None]
        for key in keys:
            out += [a for a in to_run(defs, instance, phase.members, key, lineage).to_run if a not in out]
    return out
