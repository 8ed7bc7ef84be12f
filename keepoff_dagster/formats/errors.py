"""The one error type for bad input data: it names the file, where in it, and what is wrong."""

from __future__ import annotations

import os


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
