"""Which assets a pass over the graph must recompute, from the instance's records, on public Dagster APIs.

An asset (of a partition) is up to date when its latest materialisation carries its current
code version and came after the latest materialisation of every parent it reads. The graph is
cut into phases, runs of unpartitioned or per-sequence assets in dependency order, so a pass
materialises it run by run (`demo.materialise_graph`). A child of an up-to-date asset whose
blocking check failed is held back, not recomputed, until that parent changes.
"""

from __future__ import annotations

import graphlib
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

from dagster import (
    AssetCheckEvaluation,
    AssetCheckKey,
    AssetKey,
    AssetRecordsFilter,
    AssetsDefinition,
    DagsterInstance,
    Definitions,
    EventLogRecord,
)

from keepoff_dagster.assets.partitions import sequence_partitions


class Lineage:
    """The graph as its asset specs declare it: each asset's parents, code version, definition and checks."""

    def __init__(self, defs: Definitions) -> None:
        self.defs = defs
        specs = defs.resolve_all_asset_specs()
        self.parents = {s.key: frozenset(dep.asset_key for dep in s.deps) for s in specs}
        self.code_version = {s.key: s.code_version for s in specs}
        self.definition = {key: a for a in defs.assets or [] if isinstance(a, AssetsDefinition) for key in a.keys}
        check_specs = [
            *(s for a in self.definition.values() for s in a.check_specs),
            *(s for c in defs.asset_checks or [] for s in c.check_specs),
        ]
        self.checks: dict[AssetKey, list[AssetCheckKey]] = {}
        for spec in check_specs:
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


class Phase(NamedTuple):
    """One run's worth of the graph: unpartitioned assets, or per-sequence ones (a run a sequence)."""

    partitioned: bool
    members: list[AssetsDefinition]

    @property
    def name(self) -> str:
        """Its asset groups in graph order, e.g. `raw + audio` or `audio + trajectory + radar, per sequence`."""
        groups = list(dict.fromkeys(a.group_names_by_key[k] for a in self.members for k in a.keys))
        return " + ".join(groups) + (", per sequence" if self.partitioned else "")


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
            out.append(Phase(number % 2 == 1, members))
    return out


def latest_materialisation(instance: DagsterInstance, key: AssetKey, partition: str | None) -> EventLogRecord | None:
    """The latest materialisation record of an asset (of one partition), or None."""
    records = instance.fetch_materializations(
        AssetRecordsFilter(asset_key=key, asset_partitions=[partition] if partition else None), limit=1
    ).records
    return records[0] if records else None


def up_to_date(
    defs: Definitions, instance: DagsterInstance, key: AssetKey, partition: str | None, lineage: Lineage | None = None
) -> bool:
    """Materialised with the current code version, and after the latest materialisation of every parent it reads.

    A parent with the same partitioning counts for the same partition; a per-sequence parent of
    an unpartitioned asset counts for all its partitions (fan-in). Code versions are what make a
    change stale: bump an asset's code_version when its logic changes.
    """
    lineage = lineage or Lineage(defs)
    record = latest_materialisation(instance, key, partition)
    if record is None or record.asset_materialization.tags.get("dagster/code_version") != lineage.code_version[key]:
        return False
    for parent in lineage.parents[key]:
        if parent not in lineage.definition:
            continue
        if lineage.partitioned(parent):
            keys = [partition] if partition else instance.get_dynamic_partitions(sequence_partitions.name)
        else:
            keys = [None]
        for parent_key in keys:
            latest = latest_materialisation(instance, parent, parent_key)
            if latest is not None and latest.storage_id > record.storage_id:
                return False
    return True


def latest_check_failed(lineage: Lineage, instance: DagsterInstance, key: AssetKey) -> bool:
    """Whether the latest evaluation of any check on the asset failed."""
    for check in lineage.checks.get(key, []):
        record = instance.get_latest_asset_check_evaluation_record(check)
        event = record.event.dagster_event if record is not None and record.event is not None else None
        evaluation = event.event_specific_data if event is not None else None
        if isinstance(evaluation, AssetCheckEvaluation) and not evaluation.passed:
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

    A checked parent is re-run with its child so that its blocking check gates the child again, and
    then so is everything else in the phase that reads it (else a sibling would be stale after the
    run, and the next pass would recompute again).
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
                if parent not in by_key and latest_materialisation(instance, parent, parent_partition) is None:
                    blocked[k] = chosen.pop(k)  # never materialised: an earlier phase held it back, so this too
                    break
                if parent not in by_key or not lineage.checks.get(parent):
                    continue
                if parent not in chosen and partition is None and latest_check_failed(lineage, instance, parent):
                    blocked[k] = chosen.pop(k)  # its up-to-date parent's blocking check failed: blocked until it changes
                    break
                chosen[parent] = by_key[parent]
        if (set(chosen), set(blocked)) == before:
            break
    return RunPlan(list({id(a): a for a in chosen.values()}.values()), list({id(a): a for a in blocked.values()}.values()))


def stale_assets(defs: Definitions, instance: DagsterInstance) -> list[AssetsDefinition]:
    """What a pass over the graph would recompute, for any partition, in phase order."""
    lineage = Lineage(defs)
    out: list[AssetsDefinition] = []
    for phase in phases(defs, lineage):
        keys = instance.get_dynamic_partitions(sequence_partitions.name) if phase.partitioned else [None]
        for key in keys:
            out += [a for a in to_run(defs, instance, phase.members, key, lineage).to_run if a not in out]
    return out
