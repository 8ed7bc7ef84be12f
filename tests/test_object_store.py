"""The graph as a cluster runs it: the lake on an S3 API (moto's server on loopback), the Dagster instance on PostgreSQL
and MLflow on a tracking server whose artifacts are on the same bucket (`deploy/local_cluster.py`)."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import local_cluster
import mlflow
import pandas as pd
import pyarrow.parquet as pq
import pytest
from upath import UPath

from keepoff_dagster.formats.errors import BadDataError
from keepoff_dagster.formats.shards import COMPLETE, read_shards, write_shards
from keepoff_dagster.resources.lake import DataLake, _upload_order
from keepoff_dagster.resources.mlflow import MODEL_NAME

ROOT = Path(__file__).resolve().parents[1]
OUR_SETTINGS = ("KEEPOFF_DATA_LAKE", "DAGSTER_HOME", "KEEPOFF_MLFLOW_TRACKING_URI", "MLFLOW_TRACKING_URI", "DAGSTER_POSTGRES_URL")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory):
    try:
        with local_cluster.local_cluster(tmp_path_factory.mktemp("cluster")) as services:
            yield services
    except local_cluster.ServiceUnavailableError as error:
        pytest.skip(str(error))


def _tiny_graph(env: dict[str, str], cwd: Path) -> dict:
    """tests/tiny_graph.py in a fresh process with `env` (the cluster's settings) over ours, less our own, from `cwd`."""
    base = {k: v for k, v in os.environ.items() if k not in OUR_SETTINGS}
    done = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "tiny_graph.py")],
        env={**base, "MLFLOW_DISABLE_TELEMETRY": "true", **env},
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(done.stdout.splitlines()[-1])


def _home(folder: Path, config: str) -> Path:
    folder.mkdir(parents=True)
    shutil.copy(ROOT / "deploy" / config, folder / "dagster.yaml")
    return folder


def test_the_whole_tiny_graph_on_s3_postgres_and_a_tracking_server_scores_as_on_local_disk(
    cluster: local_cluster.Cluster,
    tmp_path: Path,
    capsys: pytest.CaptureFixture,
    monkeypatch: pytest.MonkeyPatch,
    request: pytest.FixtureRequest,
) -> None:
    """The same graph, config and seeds on local disk (the session's tiny graph) and on the loopback cluster give the
    same evaluation, and the cluster run leaves nothing on local disk but its temporary cache, gone when it ends."""
    work, home, temporary = (tmp_path / "s3" / name for name in ("work", "home", "tmp"))
    for folder in (work, home, temporary):
        folder.mkdir(parents=True)
    dagster_home = _home(tmp_path / "s3" / "dagster_home", "dagster.postgres.yaml")
    remote = _tiny_graph(
        {
            **cluster.environment(),
            "DAGSTER_HOME": str(dagster_home),
            "HOME": str(home),
            "TMPDIR": str(temporary),
            "MPLCONFIGDIR": str(temporary / "matplotlib"),  # matplotlib's font cache: a temporary one too
        },
        work,
    )
    local = request.getfixturevalue("tiny_graph").report  # asked for after the cluster run: built meanwhile on another worker
    assert local["success"] and remote["success"] and remote["runs"] == local["runs"]
    assert remote["figures"] == local["figures"] and remote["table"] == local["table"]
    assert remote["figures"]["stage2_route_iou_short"] > 0
    with capsys.disabled():
        ratio = remote["seconds"] / local["seconds"]
        print(f"\ntiny graph: {remote['seconds']:.1f} s on the cluster, {local['seconds']:.1f} s local: x{ratio:.2f}")

    # nothing on local disk outside the temporary cache, and the lake's cache removed when the process ended
    assert sorted(p.name for p in work.iterdir()) == [] and sorted(p.name for p in home.iterdir()) == []
    assert sorted(p.name for p in dagster_home.iterdir()) == ["dagster.yaml"]
    left = [p.relative_to(temporary) for p in temporary.rglob("*") if p.is_file()]
    assert [str(p) for p in left if p.parts[0] != "matplotlib"] == []  # torch's empty torchinductor folder aside

    # everything is on the bucket, the registry and its alias on the tracking server
    for key, value in cluster.s3_env.items():
        monkeypatch.setenv(key, value)
    lake = DataLake(root=cluster.lake)
    shards = lake.path("assets", "labelled_radar_shards", "train-00-short")
    assert sorted(p.name for p in shards.iterdir()) == [COMPLETE, "part-00000.parquet"]
    assert len(read_shards(shards, columns=["timestamp"])) > 0
    for parts in (("assets", "stage2_route_model.pt"), ("raw", "train", "train-00-short", "sequence.json")):
        assert lake.path(*parts).is_file()
    assert lake.path("assets", "route_map", "test-01-short", "route_map.yaml").is_file()
    champion = mlflow.MlflowClient(cluster.tracking_uri).get_model_version_by_alias(MODEL_NAME, "champion")
    artifacts = UPath(f"s3://{local_cluster.BUCKET}/mlflow-artifacts")
    assert any(path.name == "network.pt" for path in artifacts.rglob("*")) and champion.version == "1"


def test_the_tracking_server_runs_without_mlflows_job_runner(cluster: local_cluster.Cluster) -> None:
    """`local_cluster.MLFLOW_SERVER_ENV` holds: no process of MLflow's job runner serves this cluster's tracking server
    (its queue consumers would poll at over a core of CPU for the whole session)."""
    runners = []
    for proc in (p for p in Path("/proc").iterdir() if p.name.isdigit()):
        try:
            command, environ = (proc / "cmdline").read_bytes(), (proc / "environ").read_bytes().split(b"\0")
        except OSError:  # a process that ended meanwhile
            continue
        if b"mlflow.server.jobs" in command and f"MLFLOW_TRACKING_URI={cluster.tracking_uri}".encode() in environ:
            runners.append(command.replace(b"\0", b" ").decode())
    assert runners == []


KILLED_PUBLISH = """
import sys, time
import s3fs
from keepoff_dagster.resources.lake import DataLake

put = s3fs.S3FileSystem.put


def half_then_hang(self, lpath, rpath, **kwargs):  # the step is killed halfway through sending its shards
    put(self, lpath[: len(lpath) // 2], rpath[: len(rpath) // 2], **kwargs)
    print("half", flush=True)
    time.sleep(600)


s3fs.S3FileSystem.put = half_then_hang
DataLake(root=sys.argv[1], mirror=sys.argv[2]).publish("assets", "shards")
"""


def test_a_step_killed_while_publishing_to_s3_leaves_no_partial_dataset_for_readers(
    cluster: local_cluster.Cluster, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for key, value in cluster.s3_env.items():
        monkeypatch.setenv(key, value)
    lake = DataLake(root=f"{cluster.lake}-killed", mirror=str(tmp_path / "cache"))
    old = pd.DataFrame({"scan": range(40), "version": "old"})
    write_shards(old, lake.local_path("assets", "shards"), rows_per_file=4)
    lake.publish("assets", "shards")
    folder = lake.path("assets", "shards")
    assert read_shards(folder).equals(old) and not lake.local_path("assets", "shards").exists()  # sent, cache cleared

    write_shards(old.assign(version="new"), lake.local_path("assets", "shards"), rows_per_file=4)
    step = subprocess.Popen(
        [sys.executable, "-c", KILLED_PUBLISH, lake.root, lake.mirror],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ},
    )
    try:
        assert step.stdout.readline().strip() == "half"
        step.send_signal(signal.SIGKILL)
    finally:
        step.wait(timeout=30)
    folder.fs.invalidate_cache()  # this process listed the folder before the step changed it
    objects = sorted(p.name for p in folder.iterdir())
    assert COMPLETE not in objects and 0 < len(objects) < 10  # half the new set sent; the old set and its marker gone
    for name in objects:  # each object there is whole: S3 shows an upload only once it completed
        pq.read_metadata(io.BytesIO((folder / name).read_bytes()))
    with pytest.raises(BadDataError, match="unfinished dataset folder"):
        read_shards(folder)  # what every reader of the lake's shard folders goes through


def test_a_writers_last_file_is_sent_after_everything_it_marks(tmp_path: Path) -> None:
    """sequence.json (written last) goes up after the sequence's scans and audio, in the last batch."""
    sequence = tmp_path / "raw" / "train" / "seq"
    for index, name in enumerate(["radar/1.png", "radar/2.png", "audio/1.wav", "gps/gps.csv", "sequence.json"]):
        path = sequence / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"x")
        os.utime(path, ns=(10**9 * (index + 1), 10**9 * (index + 1)))
    batches = _upload_order(tmp_path / "raw")
    names = [[p.relative_to(sequence).as_posix() for p in batch] for batch in batches]
    assert names[-1] == ["sequence.json"]
    assert sorted(name for batch in names for name in batch) == [
        "audio/1.wav",
        "gps/gps.csv",
        "radar/1.png",
        "radar/2.png",
        "sequence.json",
    ]
    assert names.index(["radar/2.png"]) > 0  # a folder's newest file after the rest of that folder
