"""``basecal diagnose DATASET --out DIR``: where the sim-to-real gap lies, which effect causes it, how far it shrinks.

Writes ``DIR/diagnosis.json``, ``DIR/report.html`` and ``DIR/effects.json``
(the verdict's fitted effects: ``basecal generate --effects DIR/effects.json``
makes the improved simulator's data, ``basecal run --model DIR/effects.json``
estimates with the corrected model). Never reads the dataset's ``truth.json``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from pipeline.io.dataset import DatasetError
from pipeline.run import RunError
from synth.app.common import (CLIError, add_output_flags, dataset_root, emit_json, input_path, number, output_path,
                              progress_bar, progress_enabled, refuse_inside)
from synth.diagnosis.diagnose import PAIR_TOP, diagnose
from synth.diagnosis.report import summary_lines, write_diagnosis
from synth.diagnosis.suite import format_table, run_suite, suite_cases

#: The most cases diagnose-suite runs in parallel (each a process that renders).
MAX_WORKERS = 64

__all__ = ["add_diagnose_parser", "cmd_diagnose", "add_suite_parser", "cmd_suite"]


def cmd_diagnose(args) -> int:
    """Handler of ``basecal diagnose``."""
    dataset = input_path(args.dataset, "DATASET")
    root = dataset_root(dataset)
    out = output_path(args.out, "--out", Path("out") / f"diagnose-{root.name or 'dataset'}")
    refuse_inside(out, root)
    bar = progress_bar(1 + 10 + PAIR_TOP, "diagnose", progress_enabled(args.quiet or args.json), unit="fit")

    def tick(step: str) -> None:
        if bar is not None:
            bar.set_postfix_str(step, refresh=False)
            bar.update(1)

    try:
        d = diagnose(dataset, rng=np.random.default_rng(args.seed), progress=tick)
    except (DatasetError, RunError, ValueError) as exc:
        raise CLIError(str(exc)) from None
    finally:
        if bar is not None:
            bar.close()
    paths = write_diagnosis(d, d.obs, d.rig, out)
    if args.json:
        emit_json({**d.to_json(), "files": {k: str(v) for k, v in paths.items()}})
    elif not args.quiet:
        for line in summary_lines(d):
            print(line)
        print(f"diagnosis written to {paths['json']}, {paths['html']}; fitted effects: {paths['effects']}")
    return 0


def add_diagnose_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``diagnose`` sub-command to an ``argparse`` sub-parsers object."""
    d = subparsers.add_parser(
        "diagnose", help="where a recording and the nominal simulator disagree, and which unmodelled effect explains it",
        description="Re-simulate every frame of a recorded dataset with its manifest's model, compare stage by stage "
                    "(image, centroid, area, depth, camera_point, encoder_point, transform), fit every candidate "
                    "unmodelled effect on some grid points and score it on the others. Writes diagnosis.json, "
                    "report.html and effects.json (for basecal generate --effects and basecal run --model). "
                    "Never reads truth.json.")
    d.add_argument("dataset", help="dataset folder (dataset.json inside)")
    d.add_argument("--out", help="output folder (default out/diagnose-<dataset name>)")
    d.add_argument("--seed", type=number(int, minimum=0), default=0, help="seed of the nominal simulations (default 0)")
    add_output_flags(d, "the summary")
    d.set_defaults(func=cmd_diagnose)
    return d



def cmd_suite(args) -> int:
    """Handler of ``basecal diagnose-suite``: exit 0 when every target of issue 13 is met, 1 otherwise."""
    out = output_path(args.out, "--out")
    n = len(suite_cases(args.seed, args.reduced))
    bar = progress_bar(n, "diagnose-suite", progress_enabled(args.quiet or args.json), unit="case")

    def tick(row) -> None:
        if bar is not None:
            bar.set_postfix_str(f"{row['case']}: {'ok' if row['ok'] else 'MISS'}", refresh=False)
            bar.update(1)

    try:
        doc = run_suite(out, seed=args.seed, reduced=args.reduced, progress=tick, keep_data=args.keep_data,
                        workers=args.workers)
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        emit_json(doc)
    elif not args.quiet:
        print(format_table(doc["rows"], doc["summary"]))
        print(f"suite written to {out / 'suite.json'} and {out / 'suite.txt'}")
    return 0 if all(v["met"] for v in doc["summary"].values()) else 1


def add_suite_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``diagnose-suite`` sub-command."""
    s = subparsers.add_parser(
        "diagnose-suite", help="check basecal diagnose on generated datasets with withheld effects",
        description="Generate datasets with one effect of the vocabulary (3 random draws each), two effects, none, "
                    "and effects outside the vocabulary; diagnose each blind (truth.json moved aside); print and "
                    "write the table (suite.json, suite.txt). Exit 1 when a target of issue 13 is not met. Renders "
                    "(needs EGL); the full suite takes several minutes.")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--seed", type=number(int, minimum=0), default=0, help="seed of the draws (default 0)")
    s.add_argument("--reduced", action="store_true", help="one case of each effect at a typical size, 2 x 16 frames")
    s.add_argument("--keep-data", action="store_true", help="keep the generated datasets under OUT/cases/")
    s.add_argument("--workers", type=number(int, minimum=1, maximum=MAX_WORKERS),
                   default=max(1, min(4, os.cpu_count() or 1)),
                   help=f"cases run in parallel (default: the cores, at most 4; at most {MAX_WORKERS})")
    add_output_flags(s, "the table")
    s.set_defaults(func=cmd_suite)
    return s
