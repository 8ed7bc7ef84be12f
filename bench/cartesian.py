"""Polar to Cartesian: the cached remap grid against rebuilding it every scan, in the same run.

Reports scans a second (median of repeats, after warm-up) and the speed-up ratio, on the
real Oxford scans when ../shared/real is present, else on a synthetic scan of the same size.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from timing import rate

from keepoff_dagster.formats import read_scan, scan_to_cartesian
from keepoff_dagster.formats.cartesian import _polar_grid, _uniform_rows
from keepoff_dagster.formats.radar import RadarScan

REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "real" / "oxford-radar-robotcar-sample" / "radar"


def load_scan() -> tuple[RadarScan, str]:
    paths = sorted(REAL.glob("*.png"))
    if paths:
        return read_scan(paths[0]), "real Oxford scan"
    rng = np.random.default_rng(0)
    power = rng.integers(0, 255, size=(400, 3768), dtype=np.uint8)
    counts = (13 + 14 * np.arange(400)).astype(np.uint16)
    return RadarScan(np.arange(400, dtype=np.int64) * 625, counts, np.ones(400, bool), power), "synthetic scan"


def scans_per_second(convert, repeats: int = 7, per_repeat: int = 10) -> float:
    """Conversions a second: `per_repeat` of them a timed pass, after three warm-up passes."""
    return rate(lambda: [convert() for _ in range(per_repeat)], per_repeat, repeats, warmup=3)


def main() -> None:
    scan, source = load_scan()

    def uncached(**options: bool) -> None:
        _polar_grid.cache_clear()
        _uniform_rows.cache_clear()
        scan_to_cartesian(scan, 0.0432, 512, 0.2, **options)

    print(f"polar -> Cartesian 512 x 512 at 0.2 m, {scan.num_azimuths} x {scan.num_bins} {source}")
    for label, options in (("uniform azimuths", {}), ("encoder azimuths", {"use_encoder_angles": True})):
        cached = scans_per_second(lambda o=options: scan_to_cartesian(scan, 0.0432, 512, 0.2, **o))
        rebuilt = scans_per_second(lambda o=options: uncached(**o))
        print(
            f"  {label}: cached grid {cached:7.1f} scans/s, grid rebuilt {rebuilt:7.1f} scans/s, ratio {cached / rebuilt:5.1f}x"
        )


if __name__ == "__main__":
    main()
