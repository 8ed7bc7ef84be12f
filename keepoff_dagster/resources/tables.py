"""Tables as Dagster shows them inline: native table metadata, and the row count and column schema of Parquet data."""

from __future__ import annotations

import math

import pandas as pd
import pyarrow as pa
from dagster import MetadataValue, TableColumn, TableMetadataValue, TableRecord, TableSchema


def _column_type(dtype: object) -> str:
    if pd.api.types.is_bool_dtype(dtype):
        return "bool"
    if pd.api.types.is_integer_dtype(dtype):
        return "int"
    if pd.api.types.is_float_dtype(dtype):
        return "float"
    return "string"


def _cell(value: object, digits: int) -> str | int | float | bool | None:
    """A table cell: floats rounded to `digits` (NaN: empty), numpy scalars as Python ones, anything else as text."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    if isinstance(value, bool | int | str):
        return value
    if hasattr(value, "item"):  # numpy scalars
        return _cell(value.item(), digits)
    if isinstance(value, float):
        return round(value, digits)
    return str(value)


def table_metadata(frame: pd.DataFrame, digits: int = 3) -> TableMetadataValue:
    """A DataFrame as Dagster's native table (rendered inline, sortable), floats to `digits` places."""
    records = [TableRecord({str(k): _cell(v, digits) for k, v in row.items()}) for row in frame.to_dict("records")]
    return MetadataValue.table(records, _frame_schema(frame))


def _frame_schema(frame: pd.DataFrame) -> TableSchema:
    return TableSchema(columns=[TableColumn(str(name), _column_type(dtype)) for name, dtype in frame.dtypes.items()])


def table_frame(table: TableMetadataValue) -> pd.DataFrame:
    """The inverse of table_metadata, for reports built from stored metadata."""
    return pd.DataFrame([record.data for record in table.records], columns=[c.name for c in table.schema.columns])


def _arrow_type(kind: pa.DataType) -> str:
    if pa.types.is_integer(kind):
        return "int"
    if pa.types.is_floating(kind):
        return "float"
    if pa.types.is_boolean(kind):
        return "bool"
    return "bytes" if pa.types.is_binary(kind) or pa.types.is_large_binary(kind) else "string"


def parquet_metadata(schema: pa.Schema | pd.DataFrame, rows: int) -> dict[str, object]:
    """`dagster/row_count` and `dagster/column_schema` (the asset's Columns view) of Parquet data."""
    if isinstance(schema, pd.DataFrame):
        columns = _frame_schema(schema)
    else:
        columns = TableSchema(columns=[TableColumn(field.name, _arrow_type(field.type)) for field in schema])
    return {"dagster/row_count": int(rows), "dagster/column_schema": columns}


def warnings_metadata(context: object, lines: list[str]) -> dict[str, object]:
    """The input warnings an asset's readers raised (`formats.errors.recorded_warnings`): each logged as a warning, and
    in the output's metadata as a count and the lines themselves (nothing when there were none)."""
    for line in lines:
        context.log.warning(line)
    if not lines:
        return {}
    return {"input_warnings": len(lines), "input_warning_lines": MetadataValue.md("\n".join(f"- {line}" for line in lines))}
