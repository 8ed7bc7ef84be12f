"""Route maps: the world-frame geometry of fused scans, the ROS map_server files, the shadow measure, the CLI's refusals."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from conftest import keepoff

from keepoff_dagster.formats import GeodeticOrigin
from keepoff_dagster.formats.cartesian import pixel_coordinates
from keepoff_dagster.formats.ros_map import FREE, OCCUPIED, UNKNOWN_CELL, read_ros_map
from keepoff_dagster.mapping.drive import DriveMap, save_drive_map
from keepoff_dagster.mapping.grid import PlacedScan, RouteMap, RouteMapConfig
from keepoff_dagster.mapping.truth import shadows_behind
from keepoff_dagster.trajectory.frames import vehicle_to_world

WIDTH, PIXEL = 256, 0.2  # scans 51.2 m across
PATH_EAST, PATH_HALF_WIDTH = 10.0, 1.5  # a straight path running north, 3 m wide
CONFIG = RouteMapConfig(resolution_m={"short": 0.4})


def scan_of_the_path(pose: tuple[float, float, float]) -> PlacedScan:
    """What a perfect segmenter sees from `pose`: 0.9 on the path, 0.1 elsewhere, in the scan's own frame."""
    east, _ = vehicle_to_world(*pose, *pixel_coordinates(WIDTH, PIXEL))
    probability = np.where(np.abs(east - PATH_EAST) <= PATH_HALF_WIDTH, 0.9, 0.1).astype(np.float32)
    return PlacedScan(probability, pose, PIXEL, max_range_m=25.0)


def fused(poses: list[tuple[float, float, float]], config: RouteMapConfig = CONFIG) -> RouteMap:
    route_map = RouteMap.covering(np.array([p[:2] for p in poses]), 36.3, config.resolution("short"))
    for pose in poses:
        route_map.add(scan_of_the_path(pose), config)
    return route_map


def test_two_scans_from_two_poses_put_the_path_within_a_cell_of_where_it_is() -> None:
    # facing north from the west of the path; facing south-west from north-east of it
    route_map = fused([(0.0, 0.0, np.pi / 2), (18.0, 30.0, -3 * np.pi / 4)])
    rows, columns = np.nonzero(route_map.route())
    east, north = route_map.cell_centres(rows, columns)
    cell = route_map.resolution
    assert len(rows) > 0 and np.abs(east - PATH_EAST).max() <= PATH_HALF_WIDTH + cell
    all_east = route_map.cell_centres(*np.indices(route_map.shape))[0]
    across = np.abs(all_east - PATH_EAST) <= PATH_HALF_WIDTH
    whole = [r for r in np.unique(rows) if route_map.observed[r][across[r]].all()]  # rows seeing the path's full width
    centre = np.array([east[rows == r].mean() for r in whole])  # the path's centre line, row by row
    assert len(whole) > 100 and np.abs(centre - PATH_EAST).max() <= cell
    assert north.max() - north.min() > 40  # both scans contributed: together they cover more than one scan's 50 m
    assert route_map.observations.max() == 2 and (route_map.observations == 1).any()
    inside = route_map.observed & (np.abs(all_east - PATH_EAST) < 1.0)
    assert route_map.route()[inside].all()  # every observed cell well inside the path is route


def test_the_map_painted_back_into_a_scans_frame_shows_the_path_where_the_scan_sees_it() -> None:
    poses = [(0.0, 0.0, np.pi / 2), (18.0, 30.0, -3 * np.pi / 4)]
    route_map = fused(poses)
    for pose in poses:  # from each pose that built it, and from a new one between them
        view = route_map.scan_view(pose, WIDTH, PIXEL)
        truth = scan_of_the_path(pose).probability > 0.5
        seen = np.isfinite(view)
        edge = np.abs(vehicle_to_world(*pose, *pixel_coordinates(WIDTH, PIXEL))[0] - PATH_EAST) - PATH_HALF_WIDTH
        clear = seen & (np.abs(edge) > route_map.resolution)  # a cell from the path's edge: no interpolation doubt
        assert clear.mean() > 0.5 and ((view >= 0.5) == truth)[clear].all()
    between = route_map.scan_view((9.0, 15.0, 0.0), WIDTH, PIXEL)
    assert np.isfinite(between).any() and not np.isfinite(between).all()  # partly seen by the drive, NaN beyond
    assert np.nanmax(between) > 0.5 > np.nanmin(between)


def test_a_near_look_outweighs_a_far_one_and_unobserved_cells_stay_unknown() -> None:
    route_map = RouteMap.empty((0.0, 0.0), 1.0, (200, 200))
    target = route_map.cell_of(np.array([100.5]), np.array([100.5]))
    for pose, p in (((95.0, 100.5, 0.0), 0.8), ((60.0, 100.5, 0.0), 0.2)):  # 5.5 m and 40.5 m before the cell
        probability = np.full((512, 512), p, np.float32)
        route_map.add(PlacedScan(probability, pose, 0.2, 50.0), RouteMapConfig(resolution_m={"short": 1.0}))
    assert route_map.route()[target][0]
    plain = RouteMap.empty((0.0, 0.0), 1.0, (200, 200))
    for pose, p in (((95.0, 100.5, 0.0), 0.8), ((60.0, 100.5, 0.0), 0.2)):
        plain.add(PlacedScan(np.full((512, 512), p, np.float32), pose, 0.2, 50.0), RouteMapConfig(range_decay=None))
    assert plain.log_odds[target][0] == pytest.approx(0.0, abs=1e-5)  # equal weights: the looks cancel
    assert not route_map.observed[0, 0] and np.isnan(route_map.probability[0, 0])


def test_the_map_is_written_as_map_server_loads_it(tmp_path: Path) -> None:
    route_map = fused([(0.0, 0.0, np.pi / 2)])
    drive = DriveMap("hand-built", "short", route_map, np.array([[0.0, 0.0]]), None)
    origin = GeodeticOrigin(latitude=51.75, longitude=-1.25, altitude=60.0)
    yaml_path = save_drive_map(tmp_path / "map", drive, origin)
    fields = yaml.safe_load(yaml_path.read_text())
    assert fields["image"] == "route_map.pgm" and fields["negate"] == 0 and fields["mode"] == "trinary"
    assert fields["resolution"] == pytest.approx(0.4) and fields["origin"][2] == 0.0
    assert "latitude 51.75000000, longitude -1.25000000" in yaml_path.read_text()  # the frame, in the comments
    loaded = read_ros_map(yaml_path)
    assert loaded.cells.shape == route_map.shape
    assert (loaded.cells == 0).sum() == route_map.route().sum()  # route is free
    assert (loaded.cells == 100).sum() == (route_map.observed & ~route_map.route()).sum()  # not route is occupied
    assert (loaded.cells == -1).sum() == (~route_map.observed).sum()
    # map_server's pixel (row, column) lies at origin + (column + 0.5, rows - row - 0.5) x resolution: on the path
    rows, columns = np.nonzero(loaded.cells == 0)
    east = loaded.origin[0] + (columns + 0.5) * loaded.resolution
    north = loaded.origin[1] + (loaded.cells.shape[0] - rows - 0.5) * loaded.resolution
    assert np.abs(east - PATH_EAST).max() <= PATH_HALF_WIDTH + loaded.resolution
    assert np.allclose(np.stack([east, north]), np.stack(route_map.cell_centres(rows, columns)), atol=1e-6)
    assert (tmp_path / "map" / "route_map.pgm").read_bytes().startswith(b"P5")  # binary PGM, as map_server reads
    image = cv2.imread(str(tmp_path / "map" / "route_map.pgm"), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(image)) == {FREE, OCCUPIED, UNKNOWN_CELL}
    probability = np.load(tmp_path / "map" / "route_probability.npy")
    looks = np.load(tmp_path / "map" / "observations.npy")
    assert probability.dtype == np.float32 and looks.dtype == np.int32 and np.isnan(probability[looks == 0]).all()
    assert not list((tmp_path / "map").glob(".*"))  # no temporary file left


def test_shadow_behind_an_obstacle_counts_only_its_first_metres() -> None:
    width, pixel = 256, 0.5  # 64 m to the edge
    forward, right = pixel_coordinates(width, pixel)
    ahead = (np.abs(right) < 2.0) & (forward > 10.0)  # an obstacle's near face at 10 m, its shadow to the edge
    near = shadows_behind(ahead, pixel, depth_m=20.0)
    assert near[ahead & (forward < 29.0)].all()
    assert not near[ahead & (forward > 31.0)].any()
    assert not near[~ahead].any()


@pytest.mark.parametrize(
    ("where", "code", "message"),
    [("inside", 2, "inside the sequence"), ("not-a-sequence", 1, "no sequence.json")],
)
def test_route_map_cli_refuses_an_output_inside_the_recording_and_a_folder_that_is_none(
    capsys: pytest.CaptureFixture[str], small_sequence: Path, tmp_path: Path, where: str, code: int, message: str
) -> None:
    source = small_sequence if where == "inside" else tmp_path
    out = small_sequence / "map" if where == "inside" else tmp_path / "out"
    done = keepoff(capsys, "route-map", str(source), "--out", str(out))
    assert done.returncode == code and message in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not out.exists()
