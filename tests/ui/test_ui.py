"""The Dagster UI in a real browser: `dagster dev` on a free port over a tiny data lake, headless Chromium via Playwright.

Run by `make test-ui` (and CI); skipped with the reason when Debian's chromium is not installed.
"""

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from dagster import DagsterInstance, materialize

from keepoff_dagster.assets import raw as raw_assets
from keepoff_dagster.definitions import build_definitions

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
def dagster_ui(tmp_path_factory: pytest.TempPathFactory):
    """A tiny lake with the raw group materialised into a persistent instance, and `dagster dev` serving it."""
    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed (apt-get install chromium; `make test-ui` does it)")
    root = tmp_path_factory.mktemp("ui")
    lake, home = root / "lake", root / "dagster_home"
    home.mkdir()
    shutil.copy(ROOT / "deploy" / "dagster.yaml", home / "dagster.yaml")
    env = {**os.environ, "KEEPOFF_DATA_LAKE": str(lake), "DAGSTER_HOME": str(home)}
    instance = DagsterInstance.from_config(str(home))
    defs = build_definitions(str(lake))
    config = {"ops": {"simulated_recordings": {"config": {"preset": "tiny", "seed": 3, "workers": 1}}}}
    result = materialize(
        [raw_assets.simulated_recordings, raw_assets.recording_catalogue],
        resources=defs.resources,
        instance=instance,
        run_config=config,
    )
    assert result.success
    instance.dispose()
    port = _free_port()
    server = subprocess.Popen(
        [
            str(Path(sys.executable).parent / "dagster"),
            "dev",
            "-w",
            str(ROOT / "workspace.yaml"),
            "-h",
            "127.0.0.1",
            "-p",
            str(port),
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 180
        while True:
            try:
                with urllib.request.urlopen(f"{url}/server_info", timeout=5):
                    break
            except OSError:
                if time.time() > deadline or server.poll() is not None:
                    raise RuntimeError("dagster dev did not start") from None
                time.sleep(1)
        yield url
    finally:
        os.killpg(server.pid, 15)
        server.wait(timeout=60)


def test_the_asset_graph_and_the_latest_materialisation_metadata_show_in_chromium(dagster_ui: str) -> None:
    from playwright.sync_api import sync_playwright

    SCREENSHOTS.mkdir(exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1600, "height": 1000})
        page.goto(f"{dagster_ui}/locations/{LOCATION}/asset-groups/raw", wait_until="networkidle", timeout=120_000)
        skip = page.get_by_role("button", name="Skip")  # the first-visit community dialog
        if skip.count():
            skip.first.click()
        page.screenshot(path=str(SCREENSHOTS / "ui_asset_graph.png"), full_page=True)  # kept when a wait below fails
        for asset in ("simulated_recordings", "recording_catalogue"):
            page.get_by_text(asset, exact=True).first.wait_for(timeout=60_000)
        page.get_by_text("Loading...").first.wait_for(state="hidden", timeout=60_000)  # the nodes' latest events
        page.screenshot(path=str(SCREENSHOTS / "ui_asset_graph.png"), full_page=True)
        page.goto(f"{dagster_ui}/assets/recording_catalogue", wait_until="networkidle", timeout=120_000)
        page.get_by_text("terrain_sessions").first.wait_for(timeout=60_000)  # a metadata key of the latest materialisation
        page.get_by_text("raw_area").first.wait_for(timeout=60_000)
        page.screenshot(path=str(SCREENSHOTS / "ui_recording_catalogue.png"), full_page=True)
        browser.close()
    assert (SCREENSHOTS / "ui_asset_graph.png").stat().st_size > 10_000
