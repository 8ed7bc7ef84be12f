"""The route study (`make study`): each configuration trained with three seeds on each lake's labelled shards, scored
per range band; mean +- standard deviation over seeds into research/results/route_study.md and .csv.

Every lake must hold `labelled_radar_shards` (`make demo`, or `make demo SEED=1 LAKE=...` for a park the tuning
never saw). A configuration is the preset's curriculum with dotted overrides, e.g.

    .venv/bin/python research/route_study.py --lake data_lake --lake /tmp/keepoff-seed1 \\
        --configuration prior-0.15 stage1.route_prior=0.15 stage2.route_prior=0.15

(without --configuration: the preset as it is). Each trained model is scored as the product predicts (its weight
average, over the curriculum's views), and by its weight average on the scan alone and its last iterate on the scan
alone, so the table shows what each averaging does to the spread between seeds (`--product-only`: the first alone).
`--train-also LAKE` adds that lake's training scans to every park's (more parks to learn from; each park is still
scored on its own test scans); `--drive-share F` keeps each training drive's first F of its scans (more drives
against more scans). `--runs A_runs.csv B_runs.csv --out STEM` tables studies run apart (other parks, other
configurations) as one, without training. `--stage1-checkpoints DIR` keeps each stage 1 there, so a later study of
what follows it (pseudo-labels, stage 2) reads it back instead of training it again.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import pandas as pd
import torch
from label_ladder import unlike_labels
from lakes import lake_park
from study import FIGURES, METHODS, STAGE2_PRIORS, markdown, read_runs, run_study, summarise

from keepoff_dagster import presets
from keepoff_dagster.formats.files import write_text_atomic
from keepoff_dagster.segmentation.config import with_overrides

ROOT = Path(__file__).resolve().parents[1]


def parse_configurations(given: list[list[str]] | None) -> dict[str, dict]:
    """{name: {dotted field: value}} from `--configuration NAME KEY=VALUE ...` (values as JSON where they parse)."""
    out: dict[str, dict] = {}
    for name, *pairs in given or [["preset"]]:
        values = {}
        for pair in pairs:
            key, sep, raw = pair.partition("=")
            if not sep:
                raise SystemExit(f"route_study: {pair!r} in configuration {name!r} is not KEY=VALUE")
            try:
                values[key] = json.loads(raw)
            except json.JSONDecodeError:
                values[key] = raw
        out[name] = values
    return out


def write_results(runs: pd.DataFrame, out: Path, header: list[str]) -> None:
    """The summary CSV, the runs CSV and the markdown tables of every figure, each written whole."""
    summary = summarise(runs)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out.with_suffix(".csv"), summary.to_csv(index=False, float_format="%.4f"))
    write_text_atomic(out.with_name(out.name + "_runs.csv"), runs.to_csv(index=False, float_format="%.4f"))
    body = "\n".join(markdown(summary, figure) for figure in FIGURES)
    write_text_atomic(out.with_suffix(".md"), "\n".join(["# Route study", "", *header, ""]) + "\n" + body)
    print(f"route study: {len(runs)} rows; {out.with_suffix('.md')} and {out.with_suffix('.csv')}")


NOTES = [
    "Scored on each park's hand-labelled test scans at the stored geometry; `all`: the range mode's scans pooled.",
    "`scored as`: the weight average (what the product saves) or the last iterate, over how many views of each scan;",
    "`cut at the route share N%`: at the model's stored cut, which calls N% of the training scans' disc route (no labels).",
]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lake", action="append", help="a data lake with labelled_radar_shards (repeat)")
    parser.add_argument(
        "--train-also", action="append", default=[], metavar="LAKE", help="a lake every park also learns from (repeat)"
    )
    parser.add_argument(
        "--drive-share",
        type=float,
        default=1.0,
        metavar="F",
        help="learn from each training drive's first F of its scans (every park's): more drives against more scans",
    )
    parser.add_argument("--runs", nargs="+", help="instead of training: tables from studies' saved *_runs.csv, pooled")
    parser.add_argument("--preset", default="demo", choices=presets.NAMES)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds (default: 0 1 2)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--configuration", nargs="+", action="append", metavar="NAME [KEY=VALUE ...]")
    parser.add_argument("--out", default=str(ROOT / "research" / "results" / "route_study"), help="path stem of .md/.csv")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--product-only", action="store_true", help="score each model the product's way alone")
    parser.add_argument(
        "--weak-labels",
        choices=("audio", "bright", "unlike", "bright-stage1"),
        default="audio",
        help="what stage 1 and the pseudo-labels merge with learn from: the audio labels, or with not-route where the "
        "ground within 12 m of the track looks unlike the route swaths (brighter, or either side: label_ladder.py); "
        "bright-stage1: those in stage 1 alone, the pseudo-labels merged with the audio labels",
    )
    parser.add_argument(
        "--stage2-prior",
        choices=STAGE2_PRIORS,
        default="preset",
        help="stage 2's PU route prior: the preset's, or stage 1's estimate of the route share among the pixels its "
        "pseudo-labels leave unlabelled (label-free)",
    )
    parser.add_argument(
        "--stage1-checkpoints",
        type=Path,
        metavar="DIR",
        help="keep each stage 1 trained there and read it back in a later study with the same park, labels and seed",
    )
    args = parser.parse_args()
    if args.runs:
        runs = pd.concat([read_runs(path) for path in args.runs], ignore_index=True)
        sources = ", ".join(f"`{Path(path).name}`" for path in args.runs)
        write_results(
            runs, Path(args.out), [f"Pooled from the runs of {sources} (each study's command in its own table).", *NOTES]
        )
        return 0
    if not args.lake:
        parser.error("--lake (one or more) or --runs is required")
    if not 0 < args.drive_share <= 1:
        parser.error(f"--drive-share {args.drive_share}: a share of each drive's scans, in (0, 1]")
    torch.set_num_threads(args.threads)
    configurations = parse_configurations(args.configuration)
    base = presets.curriculum(args.preset)
    curricula = {name: with_overrides(base, values) for name, values in configurations.items()}  # checked before training
    try:
        parks = [lake_park(given, base.train_width)[1] for given in args.lake]
        also = [lake_park(given, base.train_width)[1] for given in args.train_also]
    except FileNotFoundError as error:
        print(f"route_study: {error}", file=sys.stderr)
        return 1
    parks = [park.learning_also(also) for park in parks]
    if args.drive_share < 1:  # every training drive, each park's own and the others', cut short alike
        share = args.drive_share
        parks = [replace(p, name=f"{p.name}, each drive's first {share:.0%}", train=p.train.leading(share)) for p in parks]
    if args.weak_labels != "audio":  # issue 41: a label-free factor on the scans each park learns from
        bright, stage1_only = args.weak_labels != "unlike", args.weak_labels.endswith("-stage1")
        named = [replace(p, name=f"{p.name}, {args.weak_labels} not-route") for p in parks]
        labelled = [unlike_labels(p.train, base.threshold_box, bright_only=bright) for p in parks]
        parks = [
            replace(p, stage1_labels=labels) if stage1_only else replace(p, train=replace(p.train, labels=labels))
            for p, labels in zip(named, labelled, strict=True)
        ]
    started = time.perf_counter()
    stage1_runs: dict = {}  # configurations that differ after stage 1 share its training
    runs = pd.concat(
        [
            run_study(
                parks,
                config,
                args.seeds,
                args.methods,
                preset=args.preset,
                configuration=name if args.stage2_prior == "preset" else f"{name}, stage-2 prior by stage 1",
                say=lambda line: print(f"[{(time.perf_counter() - started) / 60:.1f} min] {line}", flush=True),
                stage1_runs=stage1_runs,
                product_only=args.product_only,
                checkpoints=args.stage1_checkpoints,
                stage2_prior=args.stage2_prior,
            )
            for name, config in curricula.items()
        ],
        ignore_index=True,
    )
    minutes = (time.perf_counter() - started) / 60
    header = [
        f"`{' '.join(['research/route_study.py', *sys.argv[1:]])}`: preset {args.preset}, training seeds "
        f"{' '.join(map(str, args.seeds))}, {minutes:.0f} min on {torch.get_num_threads()} threads.",
        "",
        "Configurations: "
        + "; ".join(f"{n} ({', '.join(f'{k}={v}' for k, v in c.items()) or 'as the preset'})" for n, c in configurations.items())
        + ".",
        *NOTES,
    ]
    write_results(runs, Path(args.out), header)
    return 0


if __name__ == "__main__":
    sys.exit(main())
