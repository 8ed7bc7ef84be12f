"""The keepoff console script."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import keepoff

from keepoff_dagster.formats.masks import write_mask

KEEPOFF = Path(sys.executable).parent / "keepoff"


def test_help_lists_the_commands_of_formats_section_6() -> None:
    """The installed console script itself (a process: the entry point pyproject.toml declares)."""
    done = subprocess.run([str(KEEPOFF), "--help"], capture_output=True, text=True, check=True)
    for command in ("simulate", "classify-audio", "segment", "evaluate"):
        assert command in done.stdout


def test_a_process_that_segments_scans_imports_no_table_library() -> None:
    """What a fresh process imports (so a process): the readers of scans and sequences and the route U-Net's inference
    leave pandas and pyarrow (80 MiB of peak memory and 0.4 s) to the code that reads or writes a table."""
    modules = "keepoff_dagster.cli keepoff_dagster.formats keepoff_dagster.segmentation.inference keepoff_dagster.sim.config"
    code = f"import sys; [__import__(m) for m in {modules.split()!r}]; print(sorted({{'pandas', 'pyarrow'}} & set(sys.modules)))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


def test_evaluate_scores_masks_matched_by_name_as_json(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    truth, predicted = tmp_path / "gt", tmp_path / "pred"
    truth_mask = np.array([[1, 1, 0, 0], [255, 255, 0, 1]], np.uint8)
    predicted_mask = np.array([[1, 0, 0, 1], [1, 0, 0, 1]], np.uint8)
    write_mask(truth / "100.png", truth_mask)
    write_mask(predicted / "100.png", predicted_mask)
    done = keepoff(capsys, "evaluate", str(predicted), str(truth))
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert (result["tp"], result["fp"], result["fn"], result["tn"]) == (2, 1, 1, 2)
    assert result["route_iou"] == 0.5 and result["pixel_accuracy"] == 4 / 6 and result["masks"] == 1
    (predicted / "100.png").unlink()
    missing = keepoff(capsys, "evaluate", str(predicted), str(truth))
    assert missing.returncode != 0 and "100.png" in missing.stderr and len(missing.stderr.strip().splitlines()) == 1
