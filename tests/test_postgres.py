"""The graph on a Dagster instance backed by a real PostgreSQL server (Debian's postgresql, started on loopback here)."""

import shutil
from collections.abc import Iterator
from pathlib import Path

import local_cluster
import pytest
from dagster import DagsterInstance, build_sensor_context, materialize

from keepoff_dagster.assets import automation
from keepoff_dagster.assets import raw as raw_assets
from keepoff_dagster.assets import trajectory as trajectory_assets
from keepoff_dagster.definitions import build_definitions


@pytest.fixture(scope="module")
def postgres(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    """A throwaway PostgreSQL server on a free loopback port (as the postgres user when the tests run as root)."""
    try:
        with local_cluster.postgres(tmp_path_factory.mktemp("postgres")) as url:
            yield {"url": f"{url}/dagster"}
    except local_cluster.ServiceUnavailableError as error:
        pytest.skip(str(error))


def test_per_sequence_assets_and_a_sensor_tick_on_a_postgres_instance(
    postgres: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    home = tmp_path / "dagster_home"
    home.mkdir()
    shutil.copy(Path(__file__).resolve().parents[1] / "deploy" / "dagster.postgres.yaml", home / "dagster.yaml")  # as documented
    monkeypatch.setenv("DAGSTER_POSTGRES_URL", postgres["url"])
    instance = DagsterInstance.from_config(str(home))
    try:
        assert type(instance.event_log_storage).__name__ == "PostgresEventLogStorage"
        defs = build_definitions(str(tmp_path / "lake"))
        raw = materialize(
            [raw_assets.simulated_recordings],
            resources=defs.resources,
            instance=instance,
            run_config={"ops": {"simulated_recordings": {"config": {"preset": "tiny", "seed": 1, "workers": 1}}}},
        )
        assert raw.success
        tick = automation.new_sequence_sensor(build_sensor_context(instance=instance, resources={"lake": defs.resources["lake"]}))
        keys = tick.dynamic_partitions_requests[0].partition_keys
        assert sorted(keys) == ["test-01-short", "train-00-short"]
        instance.add_dynamic_partitions("sequence", keys)  # what the daemon does with the sensor's request
        catalogue = materialize(
            [raw_assets.recording_catalogue, raw_assets.simulated_recordings],
            selection=[raw_assets.recording_catalogue],
            resources=defs.resources,
            instance=instance,
        )
        assert catalogue.success
        for key in keys:
            run = materialize(
                [trajectory_assets.fused_trajectory, raw_assets.recording_catalogue],
                selection=[trajectory_assets.fused_trajectory],
                partition_key=key,
                resources=defs.resources,
                instance=instance,
                run_config={"ops": {"fused_trajectory": {"config": {"ate_ratio_bound": 1.1}}}},
            )
            assert run.success
        stored = instance.get_materialized_partitions(trajectory_assets.fused_trajectory.key)
        assert stored == set(keys)
        assert set(instance.get_dynamic_partitions("sequence")) == set(keys)
    finally:
        instance.dispose()


def test_a_running_server_outlives_its_callers_folders_closing(tmp_path: Path) -> None:
    """pytest makes its temporary root 0700 whenever another pytest session starts (two suites side by side): a server
    started in a folder under it must still stop cleanly, its log kept in the folder it was given."""
    folder = tmp_path / "pg"
    closed = [p for p in folder.parents if p not in (Path("/tmp"), Path("/")) and str(p).startswith("/tmp")]
    modes = {p: p.stat().st_mode for p in closed}
    try:
        with local_cluster.postgres(folder) as url:
            for path in closed:  # as a second session's getbasetemp does to pytest-of-<user>
                path.chmod(0o700)
            assert url.startswith("postgresql+psycopg2://dagster@127.0.0.1:")
    except local_cluster.ServiceUnavailableError as error:
        pytest.skip(str(error))
    finally:
        for path, mode in modes.items():
            path.chmod(mode)
    assert "database system is shut down" in (folder / "server.log").read_text()
