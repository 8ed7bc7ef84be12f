"""Automation: a sensor that adds new sequence folders as partitions and materialises them, and weekly retraining."""

from dagster import (
    AssetSelection,
    AutomationConditionSensorDefinition,
    DefaultSensorStatus,
    RunRequest,
    ScheduleDefinition,
    SensorEvaluationContext,
    SensorResult,
    define_asset_job,
    sensor,
)

from keepoff_dagster.assets.audio import traversal_terrain
from keepoff_dagster.assets.partitions import sequence_partitions
from keepoff_dagster.assets.radar import labelled_radar_shards
from keepoff_dagster.assets.raw import recording_catalogue
from keepoff_dagster.assets.training import full_supervision_reference, no_curriculum_baseline, stage1_route_model
from keepoff_dagster.assets.trajectory import fused_trajectory, terrain_labelled_trajectory
from keepoff_dagster.formats.catalogue import SPLITS
from keepoff_dagster.resources import DataLake
from keepoff_dagster.resources.lake import RAW

catalogue_job = define_asset_job(
    "catalogue_job", selection=AssetSelection.assets(recording_catalogue), description="Catalogue the raw area."
)
sequence_job = define_asset_job(
    "sequence_job",
    selection=AssetSelection.assets(traversal_terrain, fused_trajectory, terrain_labelled_trajectory, labelled_radar_shards),
    description="One sequence: terrain from its audio, fused trajectory, wheel tracks, labelled radar shards.",
)
retraining_job = define_asset_job(
    "retraining_job",
    selection=AssetSelection.assets(stage1_route_model, no_curriculum_baseline, full_supervision_reference),
    description="Stage 1, the baseline and the full-supervision reference on the labelled training sequences; then eager.",
)
weekly_retraining = ScheduleDefinition(
    name="weekly_retraining",
    job=retraining_job,
    cron_schedule="0 3 * * 1",
    execution_timezone="UTC",
    description="Mondays 03:00 UTC: retraining_job on the sequences labelled so far (stage 2 and the evaluation follow).",
)


@sensor(
    jobs=[catalogue_job, sequence_job],
    minimum_interval_seconds=60,
    default_status=DefaultSensorStatus.STOPPED,
    description="Every minute: new sequence folders under raw/{train,test}/ become partitions, each with a sequence_job run.",
)
def new_sequence_sensor(context: SensorEvaluationContext, lake: DataLake) -> SensorResult:
    """New sequence folders under raw/{train,test}/: a partition each, a catalogue refresh, and a sequence_job run each."""
    raw = lake.path(RAW)  # listed through fsspec: local, s3:// and memory:// alike
    found = sorted({p.parent.name for split in SPLITS for p in raw.joinpath(split).glob("*/sequence.json")})
    known = set(context.instance.get_dynamic_partitions(sequence_partitions.name))
    new = [key for key in found if key not in known]
    if not new:
        return SensorResult(skip_reason=f"no new sequence folders under {raw}")
    context.log.info(f"new sequences: {', '.join(new)}")
    requests = [RunRequest(job_name="catalogue_job", run_key=f"catalogue:{'+'.join(new)}")]
    requests += [RunRequest(job_name="sequence_job", partition_key=key, run_key=f"sequence:{key}") for key in new]
    return SensorResult(run_requests=requests, dynamic_partitions_requests=[sequence_partitions.build_add_request(new)])


JOBS = [catalogue_job, sequence_job, retraining_job]
SCHEDULES = [weekly_retraining]
automation_sensor = AutomationConditionSensorDefinition(
    "default_automation_condition_sensor",
    target=AssetSelection.all(),
    default_status=DefaultSensorStatus.STOPPED,
    description="Evaluates the assets' automation conditions: after retraining_job, stage 2 and the evaluation follow (eager).",
)
SENSORS = [new_sequence_sensor, automation_sensor]
