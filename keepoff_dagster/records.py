"""The instance's records the orchestration reads: an asset's latest materialisation and a check's latest result."""

from __future__ import annotations

from dagster import AssetCheckEvaluation, AssetCheckKey, AssetKey, AssetRecordsFilter, DagsterInstance, EventLogRecord


def latest_materialisation(instance: DagsterInstance, key: AssetKey, partition: str | None) -> EventLogRecord | None:
    """The latest materialisation record of an asset (of one partition), or None."""
    records = instance.fetch_materializations(
        AssetRecordsFilter(asset_key=key, asset_partitions=[partition] if partition else None), limit=1
    ).records
    return records[0] if records else None


def latest_check_evaluation(instance: DagsterInstance, check: AssetCheckKey) -> tuple[AssetCheckEvaluation | None, str | None]:
    """(the latest evaluation of a check, the run it ran in), or (None, None) when it never ran."""
    record = instance.get_latest_asset_check_evaluation_record(check)
    event = record.event.dagster_event if record is not None and record.event is not None else None
    evaluation = event.event_specific_data if event is not None else None
    if not isinstance(evaluation, AssetCheckEvaluation):
        return None, None
    return evaluation, record.run_id
