"""`keepoff segment` over a 60-scan drive, as a user runs it over an archive: wall time, scans a second and the peak
resident memory of the command's own process (ru_maxrss from wait4, Python and torch included), for an earlier commit's
command (`--baseline`, by default d18d640, the last before the OpenVINO runtime: PyTorch) and this one's, twice: the
first run converts the model for OpenVINO and caches it (an empty cache folder made for the bench), the second reads it.

The drive is a demo-preset test sequence of 120 s (one sweep in eight: 60 scans), simulated into a temporary folder for
the run. The model is the data lake's stage-2 model when there is one (its views and cuts), else a freshly initialised
demo-sized U-Net at the demo's training width and views: the time and memory of a forward pass do not depend on the
weights. Writes bench/results/segment_drive.json.

Usage: python bench/segment_drive.py [--scans 60] [--threads 2] [--baseline d18d640]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from timing import measured

from keepoff_dagster import presets

ROOT = Path(__file__).resolve().parent.parent
KEEPOFF = Path(sys.executable).parent / "keepoff"
BASELINE = "d18d640"  # the last commit before the route U-Net ran through OpenVINO (issue 42)
COMMAND = "import sys, keepoff_dagster.cli as cli; assert cli.__file__.startswith(sys.argv[1]); sys.exit(cli.main(sys.argv[2:]))"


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


def segment(tree: Path, sequence: Path, model: Path, out: Path, threads: int, cache: Path) -> tuple[float, float]:
    """(wall seconds, peak resident MiB) of `keepoff segment` over the sequence's scans with the code in `tree`, in a
    process of its own, its converted models kept in `cache`."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(threads), "KEEPOFF_CACHE_DIR": str(cache)}
    command = [sys.executable, "-c", COMMAND, str(tree), "segment", str(sequence), "--out", str(out), "--model", str(model)]
    shutil.rmtree(out, ignore_errors=True)
    return measured(command, f"keepoff segment with {tree}", env=env, cwd=tree)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=60)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--baseline", default=BASELINE, help="the commit whose command is the baseline")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="keepoff-bench-drive-") as tmp:
        folder = Path(tmp)
        sequence = drive(folder, args.scans)
        scans = len(list((sequence / "radar").glob("*.png")))
        model, which = model_file(folder)
        baseline = folder / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(baseline), args.baseline], check=True)
        try:
            runs = {"baseline": segment(baseline, sequence, model, folder / "masks", args.threads, folder / "cache")}
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(baseline)], check=False)
        for run in ("first run", "cached"):  # the first converts the model and caches it, the second reads it
            runs[run] = segment(ROOT, sequence, model, folder / "masks", args.threads, folder / "cache")
        written = len(list((folder / "masks").glob("*_overlay.png")))
    result = {"scans": scans, "masks": written, "model": which, "threads": args.threads, "baseline": args.baseline}
    result["runs"] = {
        run: {"wall_s": round(wall, 2), "scans_per_s": round(scans / wall, 2), "peak_rss_mib": round(peak, 1)}
        for run, (wall, peak) in runs.items()
    }
    print(f"keepoff segment over a {scans}-scan drive ({which}, {args.threads} threads; the command's start included):")
    for run, (wall, peak) in runs.items():
        print(f"  {run:>9}: {wall:5.1f} s, {scans / wall:.2f} scans a second, peak resident memory {peak:.0f} MiB")
    (ROOT / "bench" / "results").mkdir(exist_ok=True)
    (ROOT / "bench" / "results" / "segment_drive.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
