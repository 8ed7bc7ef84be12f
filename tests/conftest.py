"""Shared fixtures: the real Oxford sample, a small sequence folder written with our own writers, and the whole tiny
graph materialised once a test session."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path
from unittest import mock

import numpy as np
import pandas as pd
import pytest
from dagster import AssetKey, DagsterEventType, DagsterInstance, Definitions
from filelock import FileLock

from keepoff_dagster.formats import (
    ENCODER_SIZE,
    Extrinsics,
    GeodeticOrigin,
    Microphone,
    RadarConfig,
    RadarScan,
    SequenceConfig,
    write_gps,
    write_radar_timestamps,
    write_scan,
    write_sequence_config,
    write_vo,
    write_wav,
)
from keepoff_dagster.formats.files import process_alive

MICROPHONES = (
    Microphone(name="front_left", channel=0, mount=Extrinsics(x=0.26, y=-0.28)),
    Microphone(name="front_right", channel=1, mount=Extrinsics(x=0.26, y=0.28)),
)
# The whole graph on the tiny preset, as the graph tests and the UI test materialise it.
OPEN_GATE = {
    "gate_margin": -1.0,  # the registry's bar: a 40-iteration model need not beat the baselines
    "short_iou_bound": 0.0,
    "long_iou_bound": 0.0,
    "short_over_threshold": -1.0,
    "long_over_threshold": -1.0,
    "share_of_reference": 0.0,
    "undriven_recall_bound": 0.0,
}
TRAIN = {"epochs": 20, "patience": 6, "width": 8, "batch_size": 16}  # tiny data: small batches so BatchNorm statistics settle
RUN_CONFIG = {
    "ops": {
        "simulated_recordings": {"config": {"seed": 2, "workers": 1}},  # the preset: compute.training_preset (tiny)
        "terrain_audio_clips": {"config": {"block_s": 1.0}},
        "audio_terrain_classifier": {"config": {**TRAIN, "accuracy_bound": 0.5}},
        # the comparison's mechanics (three features, two clip lengths): one epoch a training, as nothing is ranked here
        "audio_feature_comparison": {"config": {**TRAIN, "epochs": 1, "seeds": [0], "clip_lengths": [0.5, 1.0], "block_s": 1.0}},
        "fused_trajectory": {"config": {"ate_ratio_bound": 1.1}},  # 16 s to 24 s drives: too short to average the GPS bias away
        # a 40-iteration model: the gate's mechanics only (every goal at or below what any model reaches)
        "route_segmentation_evaluation": {"config": OPEN_GATE},
    }
}
REAL_SAMPLE = Path(__file__).resolve().parents[1] / ".." / "shared" / "real" / "oxford-radar-robotcar-sample"
ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("OMP_NUM_THREADS", "1")  # one test process a core (xdist): torch at one thread in each
os.environ.setdefault("KEEPOFF_CACHE_DIR", str(ROOT / ".test-cache"))  # converted models: not in the user's ~/.cache


@dataclass(frozen=True)
class TinyGraph:
    """The whole tiny graph materialised phase by phase as `make demo` runs it: its lake (MLflow's store inside), its
    Dagster home (a SQLite instance) and the report of `tiny_graph.materialise` with the progress lines it said."""

    lake: Path
    home: Path
    report: dict

    @property
    def as_built(self) -> Path:
        """The lake as the build left it, less its MLflow store: for tests that write, to copy (`lake` changes)."""
        return self.lake.with_name("lake_as_built")

    def definitions(self) -> Definitions:
        from tiny_graph import COMPUTE

        from keepoff_dagster.definitions import build_definitions

        return build_definitions(str(self.lake), compute=COMPUTE)

    def instance(self) -> DagsterInstance:
        return DagsterInstance.from_config(str(self.home))

    def copy_as_built(self, folder: Path) -> tuple[Path, Path, DagsterInstance]:
        """The lake as built copied into `folder` (an empty tracking store of its own), and a new instance there (its home, and
        the instance) that knows the graph's sequence partitions: for a test that materialises without touching the
        session's graph."""
        lake, home = folder / "lake", folder / "dagster_home"
        shutil.copytree(self.as_built, lake)
        empty_tracking_store(lake)
        home.mkdir(parents=True)
        instance = DagsterInstance.from_config(str(home))
        instance.add_dynamic_partitions("sequence", sorted({key for key, _ in self.report["run_ids"] if key}))
        return lake, home, instance


# An MLflow tracking store with no runs, made once and kept in the clone (git-ignored) for the MLflow version pinned:
# MLflow makes a new store's tables by running its schema migrations, 3 s of CPU a store.
EMPTY_TRACKING_STORE = ROOT / ".test-cache" / "empty_tracking_store"


def empty_tracking_store(lake: Path) -> Path:
    """A new lake's MLflow tracking store (where the lake's tracking resource looks), with no runs:
    a copy of `EMPTY_TRACKING_STORE`'s, which the first test process to ask makes (a file lock)."""
    import mlflow

    template = EMPTY_TRACKING_STORE / f"mlflow-{mlflow.__version__}.db"
    template.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(template.with_suffix(".lock"))):
        if not template.is_file():
            partial = template.with_suffix(".partial")
            partial.unlink(missing_ok=True)
            mlflow.MlflowClient(f"sqlite:///{partial}").search_experiments()  # the store made, as the resource makes it
            partial.rename(template)
    from keepoff_dagster.resources import DataLake, MlflowTracking

    store = Path(MlflowTracking(lake=DataLake(root=str(lake))).resolved_tracking_uri().removeprefix("sqlite:///"))
    store.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(template, store)
    return store


def _materialise_tiny_graph(folder: Path) -> None:
    """The tiny graph into `folder` (lake, dagster_home, report.json last, so a report means a whole graph)."""
    from tiny_graph import materialise

    shutil.rmtree(folder, ignore_errors=True)  # a build that failed part way
    home = folder / "dagster_home"
    home.mkdir(parents=True)
    shutil.copy(ROOT / "deploy" / "dagster.yaml", home / "dagster.yaml")
    graph = TinyGraph(folder / "lake", home, {})
    empty_tracking_store(graph.lake)
    progress: list[str] = []
    with graph.instance() as instance:
        report = materialise(graph.definitions(), instance, say=progress.append)
    assert report["success"], report
    shutil.copytree(graph.lake, graph.as_built, ignore=lambda where, _: ["mlflow"] if Path(where) == graph.lake else [])
    (folder / "report.json.partial").write_text(json.dumps({**report, "progress": progress}, default=str))
    (folder / "report.json.partial").rename(folder / "report.json")


# The tiny graph kept between test sessions in the clone (git-ignored), so that `make test-ui` after `make test` (as
# .ci/run runs them) and a second `make test` restore it in a second instead of materialising it again for a minute.
GRAPH_CACHE = ROOT / ".test-cache" / "tiny_graph"
GRAPH_INPUTS = ("keepoff_dagster", "deploy/dagster.yaml", "tests/conftest.py", "tests/tiny_graph.py", "pyproject.toml")
GRAPH_INPUTS += ("constraints.txt",)


def graph_inputs_digest() -> str:
    """A hash of everything the tiny graph is built from (`GRAPH_INPUTS`: the package's files, the tests' run config,
    the instance's settings, the pinned set): a cached graph serves only while none of it changed."""
    digest = hashlib.sha256()
    for name in GRAPH_INPUTS:
        path = ROOT / name
        files = sorted(p for p in path.rglob("*") if p.is_file() and "__pycache__" not in p.parts) if path.is_dir() else [path]
        for file in files:
            digest.update(f"{file.relative_to(ROOT)}\0".encode() + file.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def _session_graph(session: str, controller: int, private: Path) -> Path:
    """The folder of this session's tiny graph, as built (the session's tests then write on it).

    The cache's `graph` folder is restored from its pristine copy once a session (absolute paths in the Dagster
    and MLflow stores stay valid: it is always the same folder), or built there and copied when nothing of the same
    inputs was cached. While another live session holds it, this session builds its own in `private`.
    """
    graph, pristine, owner = GRAPH_CACHE / "graph", GRAPH_CACHE / f"pristine-{graph_inputs_digest()}", GRAPH_CACHE / "owner.json"
    held = json.loads(owner.read_text()) if owner.is_file() else {}
    if held.get("session") == session and (graph / "report.json").is_file():
        return graph
    if held.get("session") not in (None, session) and process_alive(held["pid"]):
        if not (private / "report.json").is_file():
            _materialise_tiny_graph(private)
        return private
    owner.write_text(json.dumps({"session": session, "pid": controller}))
    if (pristine / "report.json").is_file():
        shutil.rmtree(graph, ignore_errors=True)
        shutil.copytree(pristine, graph, symlinks=True)
        return graph
    for stale in GRAPH_CACHE.glob("pristine-*"):
        shutil.rmtree(stale)
    _materialise_tiny_graph(graph)
    shutil.copytree(graph, pristine.with_name(pristine.name + ".partial"), symlinks=True)
    pristine.with_name(pristine.name + ".partial").rename(pristine)
    return graph


def _session_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's temporary folder, which its xdist workers share (a worker's own is inside it)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def tiny_graph(tmp_path_factory: pytest.TempPathFactory) -> TinyGraph:
    """The tiny graph, built once (or restored from the clone's cache, `_session_graph`): by the first xdist worker
    that asks, under a file lock; the others wait for it. test_graph_stages.py is its one writer (it re-materialises
    and registers on it); other modules read its report or copy its lake as built."""
    shared = _session_folder(tmp_path_factory)
    controller = os.getppid() if os.environ.get("PYTEST_XDIST_WORKER") else os.getpid()
    GRAPH_CACHE.mkdir(parents=True, exist_ok=True)
    with FileLock(str(GRAPH_CACHE.with_name("tiny_graph.lock"))):
        folder = _session_graph(str(shared), controller, shared / "tiny_graph")
    return TinyGraph(folder / "lake", folder / "dagster_home", json.loads((folder / "report.json").read_text()))


@pytest.fixture(scope="session")
def tiny_simulation(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted one-worker `keepoff simulate --preset tiny` (seed 0), run once a session by the first xdist
    worker that asks (a file lock): test_sim.py reads it, test_bad_input.py compares its reruns with it. Read only."""
    from keepoff_dagster.cli import main

    shared = _session_folder(tmp_path_factory)
    raw = shared / "tiny_simulation" / "raw"  # the command moves its staging folder here when it is whole
    with FileLock(str(shared / "tiny_simulation.lock")):
        if not raw.is_dir():
            raw.parent.mkdir(exist_ok=True)
            assert main(["simulate", "--preset", "tiny", "--out", str(raw), "--workers", "1"]) == 0
    return raw


def pytest_sessionfinish(session: pytest.Session) -> None:
    """The controller gives the cached tiny graph back (a session killed before this leaves a dead pid: free too)."""
    owner = GRAPH_CACHE / "owner.json"
    if not os.environ.get("PYTEST_XDIST_WORKER") and owner.is_file() and json.loads(owner.read_text())["pid"] == os.getpid():
        owner.unlink()


def keepoff(capture: pytest.CaptureFixture[str], *argv: str, lake: Path | None = None) -> subprocess.CompletedProcess:
    """`keepoff ARGV` in this process (over the data lake `lake` when given): its exit status and what the test wrote
    to stdout and stderr since they were last read (`capfd`: at the file descriptors, as a subprocess's would be);
    argparse's own exits caught."""
    from keepoff_dagster.cli import main

    with mock.patch.dict(os.environ, {"KEEPOFF_DATA_LAKE": str(lake)} if lake else {}):
        try:
            code = main(list(argv))
        except SystemExit as stop:
            code = int(stop.code or 0)
    out, err = capture.readouterr()
    return subprocess.CompletedProcess(["keepoff", *argv], code, out, err)


class RecordedRun:
    """A finished run read back from its instance: what the tests read of Dagster's `ExecuteInProcessResult` (events,
    materialisations, check evaluations), and outputs loaded through the assets' IO managers."""

    def __init__(self, defs: Definitions, instance: DagsterInstance, run_id: str, partition: str | None) -> None:
        self.defs, self.instance, self.partition = defs, instance, partition
        self.dagster_run = instance.get_run_by_id(run_id)
        self.all_events = [entry.dagster_event for entry in instance.all_logs(run_id) if entry.is_dagster_event]

    @property
    def success(self) -> bool:
        return self.dagster_run.is_success

    def get_asset_materialization_events(self) -> list:
        return [event for event in self.all_events if event.is_step_materialization]

    def asset_materializations_for_node(self, node: str) -> list:
        events = self.get_asset_materialization_events()
        return [event.step_materialization_data.materialization for event in events if event.step_key == node]

    def get_asset_check_evaluations(self) -> list:
        return [e.asset_check_evaluation_data for e in self.all_events if e.event_type == DagsterEventType.ASSET_CHECK_EVALUATION]

    def get_step_success_events(self) -> list:
        return [event for event in self.all_events if event.is_step_success]

    def output_for_node(self, node: str) -> object:
        return self.defs.load_asset_value(AssetKey(node), instance=self.instance, partition_key=self.partition)


@pytest.fixture(scope="session")
def real_sample() -> Path:
    """The real Navtech scans of ../shared/real; skipped with the reason when the folder is absent."""
    if not (REAL_SAMPLE / "radar").is_dir():
        pytest.skip(f"real Oxford sample not found at {REAL_SAMPLE.resolve()} (it lives in ../shared, beside the repo)")
    return REAL_SAMPLE.resolve()


def synthetic_scan(timestamp_us: int, num_azimuths: int = 40, num_bins: int = 64, seed: int = 0) -> RadarScan:
    """A small valid scan: evenly spaced encoder counts, 250 ms sweep, random power."""
    rng = np.random.default_rng(seed)
    step = ENCODER_SIZE // num_azimuths
    return RadarScan(
        timestamps_us=timestamp_us + np.arange(num_azimuths, dtype=np.int64) * (250_000 // num_azimuths),
        encoder_counts=(np.arange(num_azimuths) * step).astype(np.uint16),
        valid=np.ones(num_azimuths, dtype=bool),
        power=rng.integers(0, 255, size=(num_azimuths, num_bins), dtype=np.uint8),
    )


def gps_frame(timestamps_us: np.ndarray) -> pd.DataFrame:
    n = len(timestamps_us)
    return pd.DataFrame(
        {
            "timestamp": timestamps_us,
            "num_satellites": np.full(n, 8),
            "latitude": 51.7596 + np.arange(n) * 1e-6,
            "longitude": np.full(n, -1.2536),
            "altitude": np.full(n, 60.0),
            "latitude_sigma": np.full(n, 2.0),
            "longitude_sigma": np.full(n, 2.0),
            "altitude_sigma": np.full(n, 3.0),
            "northing": 5735700.0 + np.arange(n),
            "easting": np.full(n, 620000.0),
            "down": np.full(n, -60.0),
            "utm_zone": ["30U"] * n,
        }
    )


def vo_frame(timestamps_us: np.ndarray) -> pd.DataFrame:
    n = len(timestamps_us) - 1
    return pd.DataFrame(
        {
            "source_timestamp": timestamps_us[1:],
            "destination_timestamp": timestamps_us[:-1],
            "x": np.full(n, 0.1),
            "y": np.zeros(n),
            "z": np.zeros(n),
            "roll": np.zeros(n),
            "pitch": np.zeros(n),
            "yaw": np.full(n, 0.01),
        }
    )


def write_small_sequence(folder: Path, sequence_id: str = "seq-a", num_scans: int = 3) -> Path:
    """Write a complete small sequence folder through the project's writers."""
    start = 1_700_000_000_000_000
    config = SequenceConfig(
        sequence_id=sequence_id,
        radar=RadarConfig(num_azimuths=40, num_bins=64, range_resolution_m=0.5),
        microphones=MICROPHONES,
        origin=GeodeticOrigin(latitude=51.7596, longitude=-1.2536, altitude=60.0),
    )
    write_sequence_config(folder / "sequence.json", config)
    stamps = start + np.arange(num_scans, dtype=np.int64) * 250_000
    for i, stamp in enumerate(stamps):
        write_scan(folder / "radar" / f"{stamp}.png", synthetic_scan(int(stamp), seed=i))
    write_radar_timestamps(folder / "radar.timestamps", stamps, np.ones(num_scans, dtype=bool))
    write_gps(folder / "gps" / "gps.csv", gps_frame(start + np.arange(5, dtype=np.int64) * 1_000_000))
    write_vo(folder / "vo" / "vo.csv", vo_frame(start + np.arange(20, dtype=np.int64) * 100_000))
    write_wav(folder / "audio" / f"{start}.wav", np.zeros((44_100, 2), dtype=np.float32), 44_100)
    return folder


def labelled_shards(
    folder: Path, sequence_id: str = "seq", split: str = "train", hand_labels: bool = False, scans: int = 4
) -> Path:
    """A sequence's labelled shard folder: 128-pixel random scans crossed by a road of weak (and, if asked, hand) labels."""
    from keepoff_dagster.radar.scans import LabelledScan
    from keepoff_dagster.radar.shards import ShardWriter, shard_row

    rng = np.random.default_rng(0)
    truth = np.zeros((128, 128), np.uint8)
    truth[56:72, :] = 1
    with ShardWriter(folder) as writer:
        for k in range(scans):
            image = rng.integers(0, 255, (128, 128), dtype=np.uint8)
            labels = np.full((128, 128), 255, np.uint8)
            labels[60:68, 20:100], labels[20:28, 20:100] = 1, 0
            scan = LabelledScan(k, (0.0, 0.0, 0.0), 0.5, image, labels, truth if hand_labels else None, None, {}, {}, 0.0, 0.0)
            writer.add(shard_row(scan, sequence_id, split, "short", 0.0438, 0.2))
    return folder


@pytest.fixture
def small_sequence(tmp_path: Path) -> Path:
    return write_small_sequence(tmp_path / "seq-a")


@pytest.fixture
def raw_area(tmp_path: Path) -> Path:
    """A raw area with one training sequence, one test sequence and a terrain session each terrain."""
    raw = tmp_path / "lake" / "raw"
    write_small_sequence(raw / "train" / "seq-train", "seq-train")
    write_small_sequence(raw / "test" / "seq-test", "seq-test", num_scans=2)
    for terrain in ("grass", "gravel", "asphalt"):
        write_wav(raw / "terrain_audio" / terrain / "session-0.wav", np.zeros((22_050, 2), dtype=np.float32), 44_100)
    return raw


# The longest modules first, longest to shortest (as `--durations` last measured them: from about 340 s down to 30 s), so
# that the short ones fill in around them and no long one is left to run alone at the end (xdist hands each worker a
# module at a time, in this order; `make test` passes --no-loadscope-reorder). The multiprocess executor's module, which
# waits on the tiny graph, follows the object store's, whose cluster run the graph is built beside.
LONGEST_FIRST = (
    "test_graph_stages.py",
    "test_object_store.py",
    "test_multiprocess_executor.py",
    "test_bad_input.py",
    "test_training_resume.py",
    "test_assets.py",
    "test_definitions.py",
    "test_distributed.py",
    "test_torchrun_stage.py",
    "test_sim.py",
    "test_postgres.py",
    "test_route_study.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Under xdist, the longest modules first (`LONGEST_FIRST`); alone, pytest's own order."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
        items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


@pytest.fixture
def route_model(tmp_path: Path) -> Path:
    """An untrained small route U-Net's model file (the CLI's --model)."""
    import torch

    from keepoff_dagster.segmentation.unet import UNet, UNetConfig, to_artifact

    path = tmp_path / "route.pt"
    torch.manual_seed(0)
    torch.save(to_artifact(UNet(UNetConfig(depth=2, width=4)).eval(), {"train_width": 64}), path)
    return path


@pytest.fixture
def terrain_model(tmp_path: Path) -> Path:
    """An untrained small terrain CNN's model file, learnt (as it says) from 0.5 s mel clips."""
    import torch

    from keepoff_dagster.audio import model as audio_model
    from keepoff_dagster.audio.features import FeatureConfig

    path = tmp_path / "terrain.pt"
    torch.manual_seed(0)
    cnn = audio_model.CnnConfig(width=2, blocks=1)
    config = {"feature": "mel", "clip_s": 0.5, "features": asdict(FeatureConfig()), "cnn": asdict(cnn), "terrains": []}
    audio_model.save_artifact(path, audio_model.to_artifact(audio_model.TerrainCNN(cnn).eval(), config))
    return path


@pytest.fixture
def wav(tmp_path: Path) -> Path:
    """One second of two-channel noise, named by its start time as the recorder names its WAVs."""
    path = tmp_path / "1700000000000000.wav"
    rng = np.random.default_rng(0)
    write_wav(path, 0.1 * rng.standard_normal((44_100, 2)).astype(np.float32), 44_100)
    return path
