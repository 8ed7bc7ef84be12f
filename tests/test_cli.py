"""The keepoff console script."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

KEEPOFF = Path(sys.executable).parent / "keepoff"


def test_help_lists_the_commands_of_formats_section_6() -> None:
    done = subprocess.run([str(KEEPOFF), "--help"], capture_output=True, text=True, check=True)
    for command in ("simulate", "classify-audio", "segment", "evaluate"):
        assert command in done.stdout


def test_a_command_not_built_yet_exits_non_zero_saying_so() -> None:
    done = subprocess.run([str(KEEPOFF), "evaluate", "a", "b"], capture_output=True, text=True)
    assert done.returncode != 0
    assert done.stderr.strip().startswith("keepoff evaluate: not built yet")
