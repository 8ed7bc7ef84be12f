"""The training process that `torchrun` starts, a rank a process (`segmentation.distributed.train_from_spec`):

    torchrun --nproc_per_node N -m keepoff_dagster.training_process SPEC.json

Launched by Dagster (the trained-model assets, through Pipes), rank 0 sends its log lines and the
training's final figures back to the run; started by hand, it prints them.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from dagster_pipes import DAGSTER_PIPES_CONTEXT_ENV_VAR, open_dagster_pipes

from keepoff_dagster.segmentation.distributed import TrainingSpec, train_from_spec


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    spec = TrainingSpec.read(Path(args[0]))
    if DAGSTER_PIPES_CONTEXT_ENV_VAR in os.environ and int(os.environ.get("RANK", "0")) == 0:  # launched by Dagster
        with open_dagster_pipes() as pipes:
            last = train_from_spec(spec, pipes.log.info)["history"][-1]
            pipes.report_asset_materialization(
                metadata={
                    "ranks": int(os.environ.get("WORLD_SIZE", "1")),
                    "final_loss": last["loss"],
                    "final_label_iou": last["label_iou"],
                }
            )
    else:
        train_from_spec(spec, lambda line: print(line, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
