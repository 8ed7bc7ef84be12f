"""Each materialisation a new version of the asset's data, so that the UI's stale markers follow make demo's rule."""

import warnings

from dagster import AssetExecutionContext, BetaWarning, DagsterError, DataVersion, MaterializeResult, Output


def new_version(context: AssetExecutionContext, result: Output | MaterializeResult) -> Output | MaterializeResult:
    """`result` with a data version of its own run and partition: what reads the asset is stale after any new
    materialisation of it, a launch with other config included, as `staleness.up_to_date` counts it (Dagster's
    default, a hash of the code version and the inputs' versions, would not see a change of config)."""
    try:
        run_id = context.run.run_id
    except DagsterError:  # invoked directly (a unit test): no run, so no materialisation to version
        return result
    partition = context.partition_key if context.has_partition_key else ""
    version = DataVersion(f"{run_id}:{partition}")
    with warnings.catch_warnings():  # `data_version` is a beta parameter in Dagster 1.13: chosen knowingly, said once here
        warnings.simplefilter("ignore", BetaWarning)
        if isinstance(result, Output):
            return Output(result.value, result.output_name, metadata=result.metadata, data_version=version, tags=result.tags)
        return MaterializeResult(
            asset_key=result.asset_key,
            metadata=result.metadata,
            check_results=result.check_results,
            data_version=version,
            tags=result.tags,
        )
