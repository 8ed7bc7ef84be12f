"""Write a simulated dataset in the real sensor formats: terrain_audio/, train/ and test/ sequences.

Every file goes through keepoff_dagster.formats writers (atomic). The whole dataset is written
into a staging folder beside `out`, unique to the run, and swapped into place when complete;
within it each sequence's `sequence.json` is written last (a folder without one is incomplete),
and the dataset's `simulation.json` marker last of all. A folder that is not empty is replaced
only when it holds a previous simulation and the caller asks for it (`force`). Workers die with
the process that started them. Each sequence and session draws from its own seed, so the output
is byte-identical for the same config and seed, in any order.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from keepoff_dagster import __version__
from keepoff_dagster.formats import (
    Extrinsics,
    GeodeticOrigin,
    Microphone,
    RadarConfig,
    SequenceConfig,
    write_gps,
    write_mask,
    write_radar_timestamps,
    write_scan,
    write_sequence_config,
    write_vo,
    write_wav,
)
from keepoff_dagster.formats.files import atomic_path, replace_folder, write_text_atomic, writing_folder
from keepoff_dagster.formats.png import encode_image
from keepoff_dagster.formats.sequence import TERRAINS
from keepoff_dagster.sim import audio as sim_audio
from keepoff_dagster.sim.config import SequenceSpec, SimulationConfig
from keepoff_dagster.sim.navigation import nominal_gps_times, simulate_gps, simulate_vo
from keepoff_dagster.sim.radar import range_settings, render_scan
from keepoff_dagster.sim.route import Trajectory, drive, plan_route
from keepoff_dagster.sim.truth import scan_mask, wheel_terrain
from keepoff_dagster.sim.world import World, generate_world
from keepoff_dagster.trajectory.geodesy import LocalFrame
from keepoff_dagster.workers import machine_cores, run_jobs

log = logging.getLogger(__name__)
TILE_SPACING_M = 800.0
ROUTE_MARGIN = 1.8
AUDIO_TERRAIN_STEP_S = 0.005  # how often the terrain under each wheel is looked up for the audio
MARKER = "simulation.json"
"""Written last into a simulated dataset's root: what made it; its presence says the dataset is whole."""
SOURCE = "keepoff simulator"


class SimulationOutputError(ValueError):
    """`out` cannot take a simulated dataset without losing what is there."""


@dataclass(frozen=True)
class SequencePlan:
    """What one sequence of a config is: its id, tile, start time and seed stream."""

    index: int
    spec: SequenceSpec

    @property
    def sequence_id(self) -> str:
        return f"{self.spec.split}-{self.index:02d}-{self.spec.range_mode}"


def sequence_plans(config: SimulationConfig) -> list[SequencePlan]:
    return [SequencePlan(i, spec) for i, spec in enumerate(config.sequences)]


def build_tile(config: SimulationConfig, plan: SequencePlan, seed: int) -> tuple[World, Trajectory]:
    """The sequence's own park tile and the vehicle's true trajectory on it."""
    rng = np.random.default_rng([seed, 1, plan.index])
    length = plan.spec.duration_s * float(np.mean(config.vehicle.speed_mps)) * ROUTE_MARGIN + 60

    def planner(paths, path_id, rng_):
        return plan_route(
            paths, path_id, rng_, config.vehicle, length, config.world.size_m, start_by_undriven=plan.spec.start_by_undriven
        )

    world, route = generate_world(config.world, config.radar, rng, planner)
    return world, drive(route, config.vehicle, plan.spec.duration_s, rng)


def tile_frame(config: SimulationConfig, plan: SequencePlan) -> LocalFrame:
    """Each tile is a different place: its origin lies TILE_SPACING_M east of the previous one."""
    base = LocalFrame(config.origin_latitude, config.origin_longitude, config.origin_altitude_m)
    lat, lon = base.to_geodetic(np.array([plan.index * TILE_SPACING_M]), np.array([0.0]))
    return LocalFrame(float(lat[0]), float(lon[0]), config.origin_altitude_m)


def sequence_config(config: SimulationConfig, plan: SequencePlan, frame: LocalFrame, seed: int) -> SequenceConfig:
    bins, resolution = range_settings(config.radar, plan.spec.range_mode)
    v = config.vehicle
    return SequenceConfig(
        sequence_id=plan.sequence_id,
        radar=RadarConfig(
            range_mode=plan.spec.range_mode,
            num_azimuths=config.radar.num_azimuths,
            num_bins=bins,
            range_resolution_m=resolution,
            rotation_hz=config.radar.rotation_hz,
            beam_width_deg=config.radar.beam_width_deg,
            mount=Extrinsics(z=-config.radar.height_m),
        ),
        microphones=(
            Microphone(name="front_left", channel=0, mount=Extrinsics(x=v.microphone_x_m, y=-v.microphone_y_m)),
            Microphone(name="front_right", channel=1, mount=Extrinsics(x=v.microphone_x_m, y=v.microphone_y_m)),
        ),
        audio_sample_rate=config.audio.sample_rate,
        wheel_width_m=v.wheel_width_m,
        vehicle_length_m=v.length_m,
        vehicle_width_m=v.width_m,
        origin=GeodeticOrigin(latitude=frame.latitude, longitude=frame.longitude, altitude=frame.altitude),
        provenance={
            "source": "keepoff simulator",
            "version": __version__,
            "preset": config.preset,
            "seed": seed,
            "split": plan.spec.split,
            "tile_index": plan.index,
        },
    )


def scan_start_times(config: SimulationConfig, duration_s: float) -> np.ndarray:
    """Start of each written sweep (seconds): one sweep in `scan_stride`, from 1 s in."""
    period = config.radar.scan_stride / config.radar.rotation_hz
    return np.arange(1.0, duration_s - 1 / config.radar.rotation_hz, period)


def write_sequence(config: SimulationConfig, plan: SequencePlan, seed: int, out: Path) -> dict[str, object]:
    """Simulate one drive and write its folder (docs/formats.md section 1)."""
    world, trajectory = build_tile(config, plan, seed)
    frame = tile_frame(config, plan)
    start_us = config.start_time_us + plan.index * 3_600_000_000
    folder = out / plan.spec.split / plan.sequence_id

    rng = np.random.default_rng([seed, 3, plan.index])
    bins, resolution = range_settings(config.radar, plan.spec.range_mode)
    width, cart_res = config.cartesian.width, config.cartesian.resolution(plan.spec.range_mode)
    stamps = []
    for t0 in scan_start_times(config, plan.spec.duration_s):
        stamp = start_us + round(t0 * 1e6)
        scan = render_scan(world, trajectory, float(t0), stamp, config.radar, plan.spec.range_mode, rng)
        write_scan(folder / "radar" / f"{stamp}.png", scan)
        pose = tuple(float(v[0]) for v in trajectory.at(np.array([t0])))
        mask = scan_mask(world, config.radar, pose, float(t0), width, cart_res, bins * resolution)
        write_mask(folder / "ground_truth" / "masks" / f"{stamp}.png", mask)
        stamps.append(stamp)
    write_radar_timestamps(folder / "radar.timestamps", np.asarray(stamps), np.ones(len(stamps), dtype=bool))

    write_gps(
        folder / "gps" / "gps.csv",
        simulate_gps(trajectory, config.gps, frame, start_us, np.random.default_rng([seed, 4, plan.index])),
    )
    write_vo(folder / "vo" / "vo.csv", simulate_vo(trajectory, config.vo, start_us, np.random.default_rng([seed, 5, plan.index])))

    rate = config.audio.sample_rate
    write_wav(folder / "audio" / f"{start_us}.wav", traversal_audio(config, plan, world, trajectory, seed), rate)

    truth = folder / "ground_truth"
    poses = pd.DataFrame(
        {
            "timestamp": start_us + np.round(trajectory.t * 1e6).astype(np.int64),
            "x": trajectory.x,
            "y": trajectory.y,
            "yaw": np.angle(np.exp(1j * trajectory.yaw)),
        }
    )
    with atomic_path(truth / "poses.csv") as tmp:
        poses.to_csv(tmp, index=False, float_format="%.6f")
    t_gps = nominal_gps_times(config.gps, plan.spec.duration_s)
    left, right = wheel_terrain_at(config, world, trajectory, t_gps).T
    terrain = pd.DataFrame(
        {
            "timestamp": start_us + np.round(t_gps * 1e6).astype(np.int64),
            "terrain_left": np.asarray(TERRAINS)[left],
            "terrain_right": np.asarray(TERRAINS)[right],
        }
    )
    with atomic_path(truth / "terrain.csv") as tmp:
        terrain.to_csv(tmp, index=False)
    write_world(truth / "world", world)

    write_sequence_config(folder / "sequence.json", sequence_config(config, plan, frame, seed))  # last: the sequence is whole
    gravel_share = float(np.mean(np.concatenate([left, right]) == TERRAINS.index("gravel")))
    log.info(
        "%s: %d scans, %.0f s, wheels on gravel %.0f%% of the time",
        plan.sequence_id,
        len(stamps),
        plan.spec.duration_s,
        100 * gravel_share,
    )
    return {"sequence_id": plan.sequence_id, "split": plan.spec.split, "scans": len(stamps), "gravel_share": gravel_share}


def wheel_terrain_at(config: SimulationConfig, world: World, trajectory: Trajectory, t: np.ndarray) -> np.ndarray:
    """The terrain code under each microphone's wheel at times `t` (s): [len(t), 2], left then right."""
    v = config.vehicle
    return np.stack([wheel_terrain(world, trajectory, t, v.microphone_x_m, side * v.microphone_y_m) for side in (-1, 1)], axis=1)


def traversal_audio(config: SimulationConfig, plan: SequencePlan, world: World, trajectory: Trajectory, seed: int) -> np.ndarray:
    """The drive's two-channel wheel-microphone audio [samples, 2], each wheel hearing the terrain under it."""
    rate = config.audio.sample_rate
    codes = wheel_terrain_at(config, world, trajectory, np.arange(0, plan.spec.duration_s, AUDIO_TERRAIN_STEP_S))
    speed = np.interp(np.arange(int(plan.spec.duration_s * rate)) / rate, trajectory.t, trajectory.speed)
    return sim_audio.traversal(codes, AUDIO_TERRAIN_STEP_S, speed, config.audio, np.random.default_rng([seed, 6, plan.index]))


def write_world(folder: Path, world: World) -> None:
    """The tile itself (evaluation only): terrain and path-id rasters, and the paths with their driven flags."""

    for name, raster in (("terrain", world.terrain), ("path_id", world.path_id)):
        data = encode_image(np.flipud(raster), f"the {name} raster")  # north up
        with atomic_path(folder / f"{name}.png") as tmp:
            tmp.write_bytes(data)
    meta = {
        "size_m": world.size_m,
        "resolution_m": world.resolution_m,
        "frame": "x east, y north, tile centred on the origin; PNG row 0 is north",
        "terrain_codes": dict(enumerate(TERRAINS)),
        "paths": [
            {"path_id": k + 1, "kind": p.kind, "width_m": round(p.width_m, 3), "driven": p.driven}
            for k, p in enumerate(world.paths)
        ],
    }
    write_text_atomic(folder / "world.json", json.dumps(meta, indent=2) + "\n")


def write_session(config: SimulationConfig, terrain: str, index: int, seed: int, out: Path) -> dict[str, object]:
    """One per-terrain audio session: terrain_audio/<terrain>/<terrain>-<index>.wav."""
    rng = np.random.default_rng([seed, 2, TERRAINS.index(terrain), index])
    samples = sim_audio.terrain_session(terrain, config.audio, config.vehicle.speed_mps, rng)
    write_wav(out / "terrain_audio" / terrain / f"{terrain}-{index:02d}.wav", samples, config.audio.sample_rate)
    return {"terrain": terrain, "session": index, "seconds": config.audio.session_s}


def simulation_info(folder: str | Path) -> dict[str, object] | None:
    """What `folder`'s simulation marker says (source, version, preset, seed), or None if it is no whole simulation.

    A raw area simulated before the marker existed counts too when it holds nothing but the
    simulator's folders and every sequence.json there names the simulator.
    """
    folder = Path(folder)
    try:
        info = json.loads((folder / MARKER).read_text())
    except FileNotFoundError:
        return _unmarked_simulation(folder)
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) and info.get("source") == SOURCE else None


def _unmarked_simulation(folder: Path) -> dict[str, object] | None:
    if not folder.is_dir() or {p.name for p in folder.iterdir()} - {"terrain_audio", "train", "test", "preview.png"}:
        return None
    provenance = []
    for path in sorted(folder.glob("*/*/sequence.json")):
        try:
            provenance.append(json.loads(path.read_text()).get("provenance", {}))
        except (OSError, ValueError, AttributeError):
            return None
    if not provenance or any(p.get("source") != SOURCE for p in provenance):
        return None
    return {"source": SOURCE, "preset": provenance[0].get("preset"), "seed": provenance[0].get("seed")}


def check_output(out: Path, force: bool) -> None:
    """Raise SimulationOutputError unless writing into `out` loses nothing a user kept there."""
    if out.exists() and not out.is_dir():
        raise SimulationOutputError(f"{out}: a file, not a folder")
    if not out.exists() or not any(out.iterdir()):
        return
    previous = simulation_info(out)
    if previous is None:
        raise SimulationOutputError(f"{out}: not empty and not a keepoff simulation; give an empty or new folder")
    if not force:
        raise SimulationOutputError(
            f"{out}: holds a simulation (preset {previous.get('preset')}, seed {previous.get('seed')}); "
            "pass --force to replace it whole"
        )


def simulate(
    config: SimulationConfig, out: str | Path, seed: int = 0, workers: int = 1, force: bool = False
) -> list[dict[str, object]]:
    """Write the whole dataset as `out` (a raw area); `workers` > 1 simulates in parallel processes.

    A previous simulation in `out` is replaced whole when `force` is set; anything else there is refused.
    """
    out = Path(out).absolute()
    with writing_folder(out, "simulate") as staging:
        check_output(out, force)  # under the lock: a writer that finished meanwhile is seen; a refusal leaves nothing
        results = _run_jobs(config, staging, seed, workers)
        marker = {"source": SOURCE, "version": __version__, "preset": config.preset, "seed": seed}
        write_text_atomic(staging / MARKER, json.dumps(marker, indent=2, sort_keys=True) + "\n")
        replace_folder(staging, out)
    return results


def worker_processes(config: SimulationConfig, asked: int) -> tuple[int, str | None]:
    """The worker processes a simulation of `config` starts for `asked`: at most the cores and the jobs (a session or a
    sequence each), since more only wait and each costs a Python; and, when it is fewer than asked, why."""
    jobs = len(TERRAINS) * config.audio.sessions_per_terrain + len(config.sequences)
    cores = machine_cores()
    workers = max(1, min(asked, cores, jobs))
    return workers, None if workers == asked else f"{asked} asked: at most the {cores} cores and the {jobs} jobs"


def _run_jobs(config: SimulationConfig, out: Path, seed: int, workers: int) -> list[dict[str, object]]:
    """Every session and sequence, in process or in a pool of workers (`worker_processes`, `workers.run_jobs`) forked
    from a forkserver that imported this module (all a worker runs) once: each spawned worker imported it again, 3 s of
    CPU apiece."""
    jobs = [(write_session, (config, t, k, seed, out)) for t in TERRAINS for k in range(config.audio.sessions_per_terrain)]
    jobs += [(write_sequence, (config, plan, seed, out)) for plan in sequence_plans(config)]
    workers, _ = worker_processes(config, workers)
    order = sorted(range(len(jobs)), key=lambda k: jobs[k][0] is write_session)  # the long sequences first
    return run_jobs(jobs, workers, preload=[__name__], setup=_one_opencv_thread, first=order)


def _one_opencv_thread() -> None:
    """A worker's OpenCV on one thread: the pool has a worker a core, and its own threads would only contend."""
    cv2.setNumThreads(1)
