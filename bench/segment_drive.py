"""`keepoff segment` over a 60-scan drive, as a user runs it over an archive: wall time, scans a second and the peak
resident memory of the command's own process (ru_maxrss from wait4, Python and torch included).

The drive is a demo-preset test sequence of 120 s (one sweep in eight: 60 scans), simulated into a temporary folder for
the run. The model is the data lake's stage-2 model when there is one (its views and cuts), else a freshly initialised
demo-sized U-Net at the demo's training width and views: the time and memory of a forward pass do not depend on the
weights. Writes bench/results/segment_drive.json.

Usage: python bench/segment_drive.py [--scans 60] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from timing import measured

from keepoff_dagster import presets

ROOT = Path(__file__).resolve().parent.parent
KEEPOFF = Path(sys.executable).parent / "keepoff"


def drive(folder: Path, scans: int) -> Path:
    """A demo-preset test drive of `scans` scans (its audio sessions as short as the simulator allows): its folder."""
    radar = presets.simulation("demo").radar  # a scan every scan_stride sweeps of the turning radar
    sequence = [{"split": "test", "duration_s": scans * radar.scan_stride / radar.rotation_hz}]
    command = [str(KEEPOFF), "simulate", "--preset", "demo", "--out", str(folder / "raw"), "--workers", "1"]
    command += ["--set", f"sequences={json.dumps(sequence)}"]
    command += ["--set", "audio.session_s=1", "--set", "audio.sessions_per_terrain=1"]
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    (found,) = (folder / "raw" / "test").glob("*/sequence.json")
    return found.parent


def model_file(folder: Path) -> tuple[Path, str]:
    """The lake's stage-2 model, else an untrained demo-sized one saved into `folder`; and which it is."""
    import torch

    from keepoff_dagster.resources.lake import DataLake
    from keepoff_dagster.segmentation.unet import UNet, to_artifact

    trained = DataLake().asset_file("stage2_route_model", extension=".pt")
    if trained.is_file():
        return trained, "the lake's stage-2 model"
    config = presets.curriculum("demo")
    torch.manual_seed(0)
    path = folder / "untrained.pt"
    torch.save(to_artifact(UNet(config.unet).eval(), {"train_width": config.train_width, "views": config.views}), path)
    return path, f"an untrained demo-sized U-Net (width {config.train_width}, {config.views} views)"


def segment(sequence: Path, model: Path, out: Path, threads: int) -> tuple[float, float]:
    """(wall seconds, peak resident MiB) of `keepoff segment` over the sequence's scans, in a process of its own."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    command = [str(KEEPOFF), "segment", str(sequence), "--out", str(out), "--model", str(model)]
    return measured(command, "keepoff segment", env=env)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=60)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="keepoff-bench-drive-") as tmp:
        folder = Path(tmp)
        sequence = drive(folder, args.scans)
        scans = len(list((sequence / "radar").glob("*.png")))
        model, which = model_file(folder)
        wall, peak = segment(sequence, model, folder / "masks", args.threads)
        written = len(list((folder / "masks").glob("*_overlay.png")))
    result = {"scans": scans, "masks": written, "model": which, "threads": args.threads, "wall_s": round(wall, 2)}
    result |= {"scans_per_s": round(scans / wall, 2), "peak_rss_mib": round(peak, 1)}
    print(f"keepoff segment over a {scans}-scan drive ({which}, {args.threads} threads):")
    print(f"  {wall:.1f} s, {scans / wall:.2f} scans a second (its start included), peak resident memory {peak:.0f} MiB")
    (ROOT / "bench" / "results").mkdir(exist_ok=True)
    (ROOT / "bench" / "results" / "segment_drive.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
