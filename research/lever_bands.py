"""Every route-learning lever in one table a park, from studies' saved *_runs.csv (no training): each configuration and
method as the product scores it (its weight average over its views, at p >= 0.5 and at its stored cut) beside the
threshold and the full-supervision reference, by range band, mean +- std over seeds:

    .venv/bin/python research/lever_bands.py research/results/route_study*_runs.csv --out STEM.md

A park learnt with other parks' drives is tabled under its own park, what else it learnt from beside its configuration.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd
from study import FIGURES, markdown, read_runs, summarise

from keepoff_dagster.formats.files import write_text_atomic

RUN = ["configuration", "park", "method", "weights", "views", "cut", "seed", "range_mode", "band"]


def pooled(studies: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Studies' runs (`read_runs`) as one: a run saved by two studies (a study's runs pooled into a later one) counted once, and a
    configuration name two studies gave to other runs told apart by its study ("rings (route_study_levers3)")."""
    runs = pd.concat([r.assign(study=name) for name, r in studies.items()], ignore_index=True)
    runs = runs.drop_duplicates([*RUN, *FIGURES[:3]])
    seen = runs[runs["method"] != "threshold"].groupby("configuration")["study"].nunique()
    shared = runs["configuration"].isin(seen[seen > 1].index)
    runs.loc[shared, "configuration"] = runs["configuration"] + " (" + runs["study"] + ")"
    return runs.drop(columns="study")


def product_by_park(runs: pd.DataFrame) -> pd.DataFrame:
    """`summarise`'s rows for the product's scoring alone (the most views of the weight average, the threshold), each
    park under its own name and what else it learnt from in its configuration ("rings, learnt with demo seed 2")."""
    summary = summarise(runs)
    views = summary.groupby(["configuration", "park", "method"])["views"].transform("max")
    product = summary[(summary["views"] == views) & summary["weights"].isin(["", "average"])]
    park, _, learnt = product["park"].str.partition(", ").T.to_numpy()
    configuration = product["configuration"].where(learnt == "", product["configuration"] + ", " + learnt)
    product = product.assign(park=park, configuration=configuration)
    threshold = product["method"] == "threshold"  # no seed, the same test scans: once a park
    return pd.concat([product[threshold].drop_duplicates(["park", "range_mode", "band"]), product[~threshold]])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="studies' *_runs.csv")
    parser.add_argument("--out", required=True, help="the markdown file to write")
    args = parser.parse_args()
    runs = pooled({Path(path).name.removesuffix("_runs.csv"): read_runs(path) for path in args.runs})
    sources = ", ".join(f"`{Path(path).name}`" for path in args.runs)
    text = f"# Route-learning levers by band\n\nFrom {sources}, each as the product scores it.\n\n"
    write_text_atomic(Path(args.out), text + markdown(product_by_park(runs)))
    print(f"lever bands: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
