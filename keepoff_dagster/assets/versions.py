"""The project's asset decorator: Dagster's `asset`, each materialisation a data version of its own run and partition.

Every asset of the graph is declared with `versioned_asset`, so the version is applied once, here, and
not by each asset's return: what reads an asset is stale after any new materialisation of it, a launch
with other config included, as `staleness.up_to_date` counts it (Dagster's default data version, a hash
of the code version and the inputs' versions, would not see a change of a run's config). The decorator
also keeps each asset's Config class, which the staleness rule resolves a run's config with.
"""

import functools
import inspect
import warnings
from collections.abc import Callable
from typing import Any

from dagster import (
    AssetExecutionContext,
    AssetsDefinition,
    BetaWarning,
    Config,
    DagsterError,
    DataVersion,
    MaterializeResult,
    Output,
    asset,
)

SETTINGS: dict[str, type[Config] | None] = {}  # each versioned asset's op name: its Config class (None: it takes none)


def _with_version(context: AssetExecutionContext, result: Any) -> Any:
    """`result` (an Output or MaterializeResult; anything else is passed on) with the data version of its run."""
    if not isinstance(result, Output | MaterializeResult):
        return result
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


def _versioned(fn: Callable) -> Callable:
    """`fn` with each Output or MaterializeResult it returns or yields versioned by its run (its signature kept, which
    Dagster reads for the context, inputs, config and resources)."""
    if inspect.isgeneratorfunction(fn):

        @functools.wraps(fn)
        def each(context: AssetExecutionContext, *args: Any, **kwargs: Any) -> Any:
            for item in fn(context, *args, **kwargs):
                yield _with_version(context, item)

        return each

    @functools.wraps(fn)
    def one(context: AssetExecutionContext, *args: Any, **kwargs: Any) -> Any:
        return _with_version(context, fn(context, *args, **kwargs))

    return one


def versioned_asset(**kwargs: Any) -> Callable[[Callable], AssetsDefinition]:
    """`dagster.asset(**kwargs)` whose materialisations carry their run's data version; the function's first
    parameter is its context."""

    def decorate(fn: Callable) -> AssetsDefinition:
        if next(iter(inspect.signature(fn).parameters), None) != "context":
            raise TypeError(f"{fn.__name__}: a versioned asset takes its context first (its run names the data version)")
        definition = asset(**kwargs)(_versioned(fn))
        config = inspect.signature(fn).parameters.get("config")
        SETTINGS[definition.node_def.name] = config.annotation if config is not None else None
        return definition

    return decorate


def settings_class(definition: AssetsDefinition) -> type[Config] | None:
    """The asset's Config class (its `config` parameter's type), or None when it takes no config; an error for an asset
    not declared with `versioned_asset`, whose data versions would not follow the staleness rule."""
    name = definition.node_def.name
    if name not in SETTINGS:
        raise TypeError(f"asset {name} is not declared with keepoff_dagster.assets.versions.versioned_asset")
    return SETTINGS[name]
