"""One picture of a simulated raw area, drawn from the files written (so it also checks the formats):
the world and route, a Cartesian scan with its ground truth outlined, GPS / VO / true
trajectories, and a spectrogram of each terrain."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from scipy.signal import spectrogram

from keepoff_dagster.formats import TERRAINS, UNKNOWN, Sequence, read_wav, scan_to_cartesian
from keepoff_dagster.sim.config import CartesianSpec
from keepoff_dagster.trajectory.geodesy import LocalFrame
from keepoff_dagster.trajectory.odometry import integrate_vo
from keepoff_dagster.viz import pyplot, save_figure

if TYPE_CHECKING:
    from matplotlib.axes import Axes

TERRAIN_COLOURS = np.array([[0.42, 0.66, 0.30], [0.85, 0.75, 0.55], [0.35, 0.35, 0.38]])


def _world_panel(ax: Axes, sequence: Sequence, truth: dict[str, np.ndarray]) -> None:
    folder = sequence.root / "ground_truth" / "world"
    meta = json.loads((folder / "world.json").read_text())
    terrain = cv2.imread(str(folder / "terrain.png"), cv2.IMREAD_UNCHANGED)[::4, ::4]
    path_id = cv2.imread(str(folder / "path_id.png"), cv2.IMREAD_UNCHANGED)[::4, ::4]
    image = TERRAIN_COLOURS[terrain].copy()
    undriven = [p["path_id"] for p in meta["paths"] if not p["driven"]]
    image[np.isin(path_id, undriven)] = [0.9, 0.45, 0.1]
    half = meta["size_m"] / 2
    ax.imshow(image, extent=(-half, half, -half, half))
    ax.plot(truth["x"], truth["y"], color="crimson", lw=1.2, label="route (truth)")
    ax.set_title("world: grass, gravel, asphalt; never-driven path orange", fontsize=9)
    ax.legend(loc="lower right", fontsize=7)


def _scan_panel(ax: Axes, sequence: Sequence, index: int, cartesian: CartesianSpec) -> None:
    stamp = int(sequence.scan_timestamps[index])
    scan = sequence.read_scan(stamp)
    width, res = cartesian.width, cartesian.resolution(sequence.config.radar.range_mode)
    cart = scan_to_cartesian(scan, sequence.config.radar.range_resolution_m, width, res)
    mask = sequence.true_mask(stamp)
    extent = (-width / 2 * res, width / 2 * res, -width / 2 * res, width / 2 * res)
    ax.imshow(cart, cmap="gray", vmin=np.percentile(cart, 1), vmax=np.percentile(cart, 99.7), extent=extent)
    ax.contour((mask == 1).astype(float)[::-1], levels=[0.5], colors="red", linewidths=0.6, extent=extent)
    shade = np.zeros((*mask.shape, 4))
    shade[mask == UNKNOWN] = [0.2, 0.4, 1.0, 0.35]
    ax.imshow(shade, extent=extent)
    ax.set_title(f"scan {stamp} ({sequence.config.radar.range_mode} range): route red, unknown blue", fontsize=9)
    ax.set_xlabel("right (m)")
    ax.set_ylabel("forward (m)")


def _trajectory_panel(ax: Axes, sequence: Sequence, truth: dict[str, np.ndarray]) -> None:
    origin = sequence.config.origin
    gps = sequence.gps()
    east, north = LocalFrame(origin.latitude, origin.longitude).to_local(gps["latitude"], gps["longitude"])
    vo = sequence.vo()
    t0 = vo["destination_timestamp"].iloc[0]
    start = [np.interp(t0, truth["timestamp"], truth[k]) for k in ("x", "y")] + [
        np.interp(t0, truth["timestamp"], np.unwrap(truth["yaw"]))
    ]
    dead = integrate_vo(vo, *start)
    ax.plot(truth["x"], truth["y"], "k-", lw=1.2, label="truth")
    ax.plot(dead["x"], dead["y"], "-", color="tab:blue", lw=1, label="VO alone")
    ax.plot(east, north, ".", color="tab:orange", ms=3, label="GPS (1 Hz)")
    ax.set_aspect("equal")
    ax.legend(fontsize=7)
    ax.set_title("trajectories (m east, north)", fontsize=9)


def _spectrogram_panel(ax: Axes, wav: Path, terrain: str) -> None:
    samples, rate = read_wav(wav)
    freqs, times, power = spectrogram(samples[: 5 * rate, 0], fs=rate, nperseg=441, noverlap=220)
    ax.pcolormesh(times, freqs / 1000, 10 * np.log10(power + 1e-14), shading="auto", cmap="magma")
    ax.set_title(f"{terrain}: {wav.name}, first 5 s", fontsize=9)
    ax.set_xlabel("s")
    ax.set_ylabel("kHz")


def write_preview(raw: str | Path, out: str | Path, cartesian: CartesianSpec) -> Path:
    """Draw the preview of a raw area (its first training sequence, at the simulation's geometry) into `out` (PNG, atomic)."""
    raw = Path(raw)
    folders = sorted(p.parent for p in (raw / "train").glob("*/sequence.json"))
    if not folders:
        raise FileNotFoundError(f"{raw}: no training sequence to preview")
    sequence = Sequence(folders[0])
    poses = sequence.true_poses()
    truth = {k: poses[k].to_numpy() for k in poses.columns}
    fig, axes = pyplot().subplots(2, 3, figsize=(16, 10.5))
    _world_panel(axes[0, 0], sequence, truth)
    _scan_panel(axes[0, 1], sequence, len(sequence.scan_timestamps) // 2, cartesian)
    _trajectory_panel(axes[0, 2], sequence, truth)
    for ax, terrain in zip(axes[1], TERRAINS, strict=True):
        sessions = sorted((raw / "terrain_audio" / terrain).glob("*.wav"))
        if sessions:
            _spectrogram_panel(ax, sessions[0], terrain)
    fig.suptitle(f"keepoff simulated park: {sequence.sequence_id}", fontsize=12)
    return save_figure(fig, out)
