"""The Dagster and MLflow UIs in a real browser, headless Chromium via Playwright, over a tiny data lake whose whole
graph was materialised as `make demo` does it (its registration gate open): `dagster dev` and `mlflow server` on free
loopback ports. Screenshots go to test-results/.

Run by `make test-ui` (and CI); skipped with the reason when Debian's chromium is not installed.
"""

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from local_cluster import MLFLOW_SERVER_ENV
from playwright.sync_api import expect, sync_playwright

from keepoff_dagster.resources.mlflow import MODEL_NAME

pytestmark = pytest.mark.ui
ROOT = Path(__file__).resolve().parents[2]
SCREENSHOTS = ROOT / "test-results"
LOCATION = "keepoff"  # workspace.yaml location_name
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def tiny_lake(request: pytest.FixtureRequest) -> tuple[Path, Path]:
    """(lake, DAGSTER_HOME): the session's tiny graph, materialised phase by phase as `make demo` runs it, its gate
    open (conftest's `tiny_graph`); built only when chromium is there to look at it."""
    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed (apt-get install chromium; `make test-ui` does it)")
    graph = request.getfixturevalue("tiny_graph")
    return graph.lake, graph.home


# How long a stopped server may take to shut down cleanly. Told to stop, dagster dev's code server may wait for its open
# calls for DAGSTER_GRPC_SHUTDOWN_GRACE_PERIOD (60 s unless set); three fresh-clone runs of the UI tests spent 61 s in
# teardown, a server outlasting the minute this module then gave it before SIGKILL. Dagster's own tests give dagit 10 s,
# then SIGKILL (dagster-io/dagster#29165); these servers hold nothing of the test's to save, and a stop of each took 1 to
# 2 s when it did not wait.
STOP_GRACE_S = 10
DAGSTER_DEV_ENV = {"DAGSTER_GRPC_SHUTDOWN_GRACE_PERIOD": "5"}


def _start(command: list[str], env: dict) -> subprocess.Popen:
    """A UI server in its own process group."""
    return subprocess.Popen(
        command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, start_new_session=True
    )


def _wait(server: subprocess.Popen, ready: str) -> None:
    """Until `ready` answers (3 minutes at most), else the server stopped and an error."""
    deadline = time.time() + 180
    while True:
        try:
            with urllib.request.urlopen(ready, timeout=5):
                return
        except OSError:
            if time.time() > deadline or server.poll() is not None:
                os.killpg(server.pid, 15)
                raise RuntimeError(f"{server.args[0]} did not start") from None
            time.sleep(1)


@pytest.fixture(scope="module")
def ui_servers(tiny_lake: tuple[Path, Path]):
    """`dagster dev` serving the tiny lake's instance and the MLflow UI over its store (as `make ui` and `make mlflow`
    serve them), each on a free loopback port, started together so that one's start-up overlaps the other's:
    {"dagster": url, "mlflow": url}."""
    lake, home = tiny_lake
    ports = {"dagster": _free_port(), "mlflow": _free_port()}
    urls = {name: f"http://127.0.0.1:{port}" for name, port in ports.items()}
    bin_ = Path(sys.executable).parent
    dagster = [str(bin_ / "dagster"), "dev", "-w", str(ROOT / "workspace.yaml"), "-h", "127.0.0.1"]
    dagster += ["-p", str(ports["dagster"])]
    mlflow = [str(bin_ / "mlflow"), "server", "--backend-store-uri", f"sqlite:///{lake / 'mlflow' / 'mlflow.db'}"]
    mlflow += ["--default-artifact-root", str(lake / "mlflow" / "artifacts"), "--host", "127.0.0.1"]
    mlflow += ["--port", str(ports["mlflow"]), "--workers", "1"]
    servers = {
        "dagster": _start(dagster, {**os.environ, **DAGSTER_DEV_ENV, "KEEPOFF_DATA_LAKE": str(lake), "DAGSTER_HOME": str(home)}),
        "mlflow": _start(mlflow, {**os.environ, **MLFLOW_SERVER_ENV}),
    }
    try:
        yield {"servers": servers, "urls": urls}
    finally:
        _stop([server for server in servers.values() if server.poll() is None])


@pytest.fixture(scope="module")
def dagster_ui(ui_servers: dict) -> str:
    """`dagster dev` on the tiny lake, once it answers."""
    _wait(ui_servers["servers"]["dagster"], f"{ui_servers['urls']['dagster']}/server_info")
    return ui_servers["urls"]["dagster"]


@pytest.fixture(scope="module")
def mlflow_ui(ui_servers: dict) -> str:
    """The MLflow UI over the tiny lake's store, once it answers."""
    _wait(ui_servers["servers"]["mlflow"], f"{ui_servers['urls']['mlflow']}/health")
    return ui_servers["urls"]["mlflow"]


@pytest.fixture
def page():
    """A headless Chromium page, 1600 x 1000."""

    SCREENSHOTS.mkdir(exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        yield browser.new_page(viewport={"width": 1600, "height": 1000})
        browser.close()


def _stop(servers: list[subprocess.Popen]) -> None:
    """SIGTERM to each server's process group at once; SIGKILL to those not gone within `STOP_GRACE_S`."""
    for server in servers:
        os.killpg(server.pid, signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE_S
    for server in servers:
        try:
            server.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(timeout=30)


def _dagster_page(page, url: str) -> None:
    page.goto(url, wait_until="networkidle", timeout=120_000)
    skip = page.get_by_role("button", name="Skip")  # the first-visit community dialog
    if skip.count():
        skip.first.click()


def test_the_asset_graph_and_the_latest_materialisation_metadata_show_in_chromium(dagster_ui: str, page) -> None:
    _dagster_page(page, f"{dagster_ui}/locations/{LOCATION}/asset-groups/raw")
    page.screenshot(path=str(SCREENSHOTS / "ui_asset_graph.png"), full_page=True)  # kept when a wait below fails
    for asset in ("simulated_recordings", "recording_catalogue"):
        page.get_by_text(asset, exact=True).first.wait_for(timeout=60_000)
    page.get_by_text("Loading...").first.wait_for(state="hidden", timeout=60_000)  # the nodes' latest events
    page.screenshot(path=str(SCREENSHOTS / "ui_asset_graph.png"), full_page=True)
    _dagster_page(page, f"{dagster_ui}/assets/recording_catalogue")
    page.get_by_text("terrain_sessions").first.wait_for(timeout=60_000)  # a metadata key of the latest materialisation
    page.get_by_text("raw_area").first.wait_for(timeout=60_000)
    page.screenshot(path=str(SCREENSHOTS / "ui_recording_catalogue.png"), full_page=True)
    assert (SCREENSHOTS / "ui_asset_graph.png").stat().st_size > 10_000


def test_the_runs_page_names_the_demo_phases(dagster_ui: str, page) -> None:
    _dagster_page(page, f"{dagster_ui}/runs")
    page.screenshot(path=str(SCREENSHOTS / "ui_runs.png"), full_page=True)
    for phase in ("raw + audio", "training + evaluation", "mapping, per sequence"):
        expect(page.get_by_text(phase).first).to_be_visible(timeout=60_000)  # each run's keepoff/phase tag
    for job in ("phase_1_raw_audio", "phase_5_training_evaluation", "phase_6_mapping_per_sequence"):
        expect(page.get_by_text(job).first).to_be_visible(timeout=60_000)  # each run a run of its phase's named job
    page.screenshot(path=str(SCREENSHOTS / "ui_runs.png"), full_page=True)
    assert page.get_by_text("phase_6_mapping_per_sequence").count() >= 2  # a mapping run a test and training drive


def test_the_evaluation_table_renders_inline(dagster_ui: str, page) -> None:
    _dagster_page(page, f"{dagster_ui}/assets/route_segmentation_evaluation")
    # rows of the table, in the page as it opens (markdown metadata would hide them behind "Show Markdown")
    rows = ("stage 2", "best single threshold (smoothed scan)", "full supervision (hand labels: an oracle, never registered)")
    for row in rows:
        expect(page.get_by_text(row, exact=True).first).to_be_visible(timeout=60_000)
    paper = page.get_by_text("the paper (Williams et al. 2020, real data)").first
    expect(paper).to_be_visible(timeout=60_000)
    paper.scroll_into_view_if_needed()  # the page scrolls inside its frame: bring the table into the screenshot
    expect(paper).to_be_in_viewport()
    page.screenshot(path=str(SCREENSHOTS / "ui_evaluation_table.png"))


def test_mlflow_shows_the_logged_models_and_the_champion(mlflow_ui: str, page) -> None:
    # MLflow's pages keep polling, so "networkidle" never comes: wait for what must be on them instead
    page.goto(f"{mlflow_ui}/#/models/{MODEL_NAME}", wait_until="domcontentloaded", timeout=120_000)
    expect(page.get_by_text(MODEL_NAME).first).to_be_visible(timeout=60_000)
    expect(page.get_by_text("champion").first).to_be_visible(timeout=60_000)  # the registered version's alias
    page.screenshot(path=str(SCREENSHOTS / "mlflow_registered_model.png"), full_page=True)
    page.goto(f"{mlflow_ui}/#/experiments/1/models", wait_until="domcontentloaded", timeout=120_000)
    for run in ("stage2_route_model v", "audio_terrain_classifier v"):  # logged models, by their source runs
        expect(page.get_by_text(run).first).to_be_visible(timeout=60_000)
    page.screenshot(path=str(SCREENSHOTS / "mlflow_logged_models.png"), full_page=True)
