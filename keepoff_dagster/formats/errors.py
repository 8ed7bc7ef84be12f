"""The one error type for bad input data: it names the file, where in it, and what is wrong."""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager


class BadDataError(ValueError):
    """Input data that cannot be used: names the file, where in it (if known) and what is wrong."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        problem: str,
        *,
        row: int | None = None,
        column: str | int | None = None,
    ) -> None:
        self.path = str(path)
        self.problem = problem
        self.row = row
        self.column = column
        where = []
        if row is not None:
            where.append(f"row {row}")
        if column is not None:
            where.append(f"column {column}")
        location = f" ({', '.join(where)})" if where else ""
        super().__init__(f"{self.path}{location}: {problem}")


class DataWarning(UserWarning):
    """Input that can be used but is suspect (a gap, a truncated file): one line naming the file, row and value."""


def warn_data(path: str | os.PathLike[str], problem: str, *, row: int | None = None, column: str | None = None) -> None:
    """Warn, as a DataWarning worded as a BadDataError is (file, row, column, problem): the CLI prints it as one line on
    stderr, the graph's readers record it in their output's metadata (`recorded_warnings`)."""
    warnings.warn(DataWarning(str(BadDataError(path, problem, row=row, column=column))), stacklevel=2)


@contextmanager
def recorded_warnings() -> Iterator[list[str]]:
    """The DataWarnings raised in the block, as lines (each also left to the warning machinery's own display)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DataWarning)
        lines: list[str] = []
        yield lines
    lines += [str(w.message) for w in caught if issubclass(w.category, DataWarning)]
