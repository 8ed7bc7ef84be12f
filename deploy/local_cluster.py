"""The three services a cluster's pods share, started on loopback: an S3 API (moto's server), PostgreSQL (Debian's
server, for the Dagster instance and the MLflow backend) and an MLflow tracking server (its artifacts on the bucket).

Development tooling beside the deployment files, not part of the package: for trying the scale-out layout on one
machine (`make cluster`, or `python deploy/local_cluster.py FOLDER`, starts them and writes the environment for
`make demo` to FOLDER/env.sh) and for the tests that run the graph there (pytest puts deploy/ on the import path).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

BUCKET = "keepoff"
CREDENTIALS = {"AWS_ACCESS_KEY_ID": "keepoff", "AWS_SECRET_ACCESS_KEY": "keepoff", "AWS_DEFAULT_REGION": "us-east-1"}


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _wait_for(url: str, process: subprocess.Popen, log: Path, timeout_s: float = 90) -> None:
    """Until `url` answers (any HTTP status), else an error with the server's log."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"{process.args[0]} exited with {process.returncode}: {log.read_text()[-2000:]}")
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except urllib.error.HTTPError:
            return
        except OSError:
            time.sleep(0.3)
    raise RuntimeError(f"{url} did not answer within {timeout_s:.0f} s: {log.read_text()[-2000:]}")


@contextmanager
def _server(command: list[str], url: str, log: Path, env: dict[str, str]) -> Iterator[None]:
    """A server process, up once `url` answers, stopped (its whole process group) when the block ends."""
    with open(log, "ab") as sink:
        process = subprocess.Popen(
            command, stdout=sink, stderr=subprocess.STDOUT, env={**os.environ, **env}, start_new_session=True
        )
    try:
        _wait_for(url, process, log)
        yield
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGTERM)
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()


def _postgres_binary(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    candidates = sorted(Path("/usr/lib/postgresql").glob(f"*/bin/{name}"))
    return str(candidates[-1]) if candidates else None


class ServiceUnavailableError(RuntimeError):
    """A service cannot be started on this machine (its server is not installed): the reason says what to install."""


@contextmanager
def postgres(folder: Path, databases: tuple[str, ...] = ("dagster",)) -> Iterator[str]:
    """A throwaway PostgreSQL server on a free loopback port, trusting local connections, with the user `dagster` and
    `databases`; yields the server's base URL (append the database). Its data and log are in `folder`; as root it runs
    as `postgres`, its data in a folder of its own under /tmp (removed at the end) and its log copied into `folder`."""
    initdb, pg_ctl = _postgres_binary("initdb"), _postgres_binary("pg_ctl")
    if not (initdb and pg_ctl):
        raise ServiceUnavailableError("PostgreSQL server binaries (initdb, pg_ctl) not found: apt-get install postgresql")
    server, as_user = folder, []
    if os.geteuid() == 0:  # initdb refuses to run as root
        if not shutil.which("runuser"):
            raise ServiceUnavailableError("running as root without runuser: cannot start PostgreSQL as an unprivileged user")
        # A folder of the server's own under /tmp, not inside `folder`: the postgres user must reach it for the server's
        # whole life, and a caller's private folder may close again (pytest makes its temporary root 0700 whenever
        # another pytest session starts, which once locked a running server out of its data: pg_ctl stop failed)
        server = Path(tempfile.mkdtemp(prefix="keepoff-postgres-"))
        shutil.chown(server, "postgres")
        server.chmod(0o755)
        as_user = ["runuser", "-u", "postgres", "--"]
    data, port = server / "data", free_port()

    def run(*args: str) -> None:
        done = subprocess.run([*as_user, *args], capture_output=True, text=True)
        if done.returncode:  # what the PostgreSQL tool said, not only its exit status
            raise RuntimeError(f"{' '.join(args)} exited {done.returncode}: {(done.stderr or done.stdout).strip()}")

    # a throwaway server: no flush to disk at each commit or checkpoint (a crash loses the cluster, which is thrown away
    # anyway); Dagster commits every event it records, so this is most of what the instance costs
    durability = "-c fsync=off -c synchronous_commit=off -c full_page_writes=off"
    options = f"-p {port} -k {server} -c listen_addresses=127.0.0.1 {durability}"
    try:
        run(initdb, "-D", str(data), "-U", "dagster", "--auth=trust", "-E", "UTF8")
        run(pg_ctl, "-D", str(data), "-o", options, "-l", str(server / "server.log"), "-w", "start")
        try:
            for database in databases:
                run(_postgres_binary("createdb") or "createdb", "-h", "127.0.0.1", "-p", str(port), "-U", "dagster", database)
            yield f"postgresql+psycopg2://dagster@127.0.0.1:{port}"  # SQLAlchemy 2.1 maps plain postgresql:// to psycopg 3
        finally:
            run(pg_ctl, "-D", str(data), "-m", "fast", "-w", "stop")
    finally:
        if server != folder:  # the server's log kept where the caller looks, its folder removed
            if (server / "server.log").is_file():
                folder.mkdir(parents=True, exist_ok=True)
                shutil.copy(server / "server.log", folder / "server.log")
            shutil.rmtree(server, ignore_errors=True)


@contextmanager
def s3_server(folder: Path, bucket: str = BUCKET) -> Iterator[dict[str, str]]:
    """moto's S3 server on a free loopback port with `bucket` made; yields the environment that points boto3, s3fs
    and MLflow at it (AWS_ENDPOINT_URL, which botocore reads, and the test credentials)."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {**CREDENTIALS, "AWS_ENDPOINT_URL": url, "MLFLOW_S3_ENDPOINT_URL": url}
    command = [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)]
    with _server(command, f"{url}/moto-api/", folder / "moto.log", env):
        import boto3

        client = boto3.client(
            "s3",
            endpoint_url=url,
            aws_access_key_id=CREDENTIALS["AWS_ACCESS_KEY_ID"],
            aws_secret_access_key=CREDENTIALS["AWS_SECRET_ACCESS_KEY"],
            region_name=CREDENTIALS["AWS_DEFAULT_REGION"],
        )
        client.create_bucket(Bucket=bucket)
        yield env


# MLflow's server-side jobs (its GenAI evaluation and prompt work) off: keepoff runs none, and their runner's eight
# queue consumers poll without pause, about 1.3 cores of CPU for an idle tracking server.
MLFLOW_SERVER_ENV = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}


@contextmanager
def mlflow_server(folder: Path, backend_store_uri: str, artifacts: str, env: dict[str, str]) -> Iterator[str]:
    """An MLflow tracking server on a free loopback port: runs and the registry in `backend_store_uri`, artifacts
    under `artifacts` (s3://...) served through it (clients need no S3 credentials); yields its URI."""
    port = free_port()
    mlflow = shutil.which("mlflow", path=str(Path(sys.executable).parent)) or "mlflow"
    command = [
        mlflow,
        "server",
        "--backend-store-uri",
        backend_store_uri,
        "--artifacts-destination",
        artifacts,
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--workers",
        "1",
    ]
    url = f"http://127.0.0.1:{port}"
    with _server(command, f"{url}/health", folder / "mlflow.log", {**env, **MLFLOW_SERVER_ENV}):
        yield url


@dataclass
class Cluster:
    """Where the services listen: the lake's URL on the bucket, the instance's database, the tracking server, and the
    environment a process needs to reach them (`environment()`)."""

    lake: str
    postgres_url: str
    tracking_uri: str
    s3_env: dict[str, str] = field(default_factory=dict)

    def environment(self) -> dict[str, str]:
        return {
            **self.s3_env,
            "KEEPOFF_DATA_LAKE": self.lake,
            "DAGSTER_POSTGRES_URL": self.postgres_url,
            "KEEPOFF_MLFLOW_TRACKING_URI": self.tracking_uri,
        }


@contextmanager
def local_cluster(folder: Path, bucket: str = BUCKET) -> Iterator[Cluster]:
    """The S3 API, PostgreSQL (databases `dagster` and `mlflow`) and the MLflow server, stopped when the block ends."""
    with ExitStack() as stack:
        (folder / "postgres").mkdir(parents=True, exist_ok=True)
        s3_env = stack.enter_context(s3_server(folder, bucket))
        database = stack.enter_context(postgres(folder / "postgres", ("dagster", "mlflow")))
        tracking = stack.enter_context(mlflow_server(folder, f"{database}/mlflow", f"s3://{bucket}/mlflow-artifacts", s3_env))
        yield Cluster(f"s3://{bucket}/keepoff", f"{database}/dagster", tracking, s3_env)


def main() -> int:
    """Start the services under FOLDER, print the environment for `make demo` and write it to FOLDER/env.sh;
    Ctrl-C stops them."""
    if len(sys.argv) != 2:
        print("usage: python deploy/local_cluster.py FOLDER", file=sys.stderr)
        return 2
    folder = Path(sys.argv[1]).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    try:
        with local_cluster(folder) as cluster:
            exports = "".join(f"export {key}={value}\n" for key, value in cluster.environment().items())
            (folder / "env.sh").write_text(exports)
            print(
                exports + f"# up (the lines above are in {folder / 'env.sh'}); Ctrl-C stops the S3 server, PostgreSQL "
                "and the MLflow server",
                flush=True,
            )
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
            signal.sigwait({signal.SIGINT, signal.SIGTERM})
    except ServiceUnavailableError as error:
        print(f"local_cluster: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
