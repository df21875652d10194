"""``basecal report``: Monte-Carlo accuracy sweeps and the HTML report.

Wire it into the CLI with :func:`add_report_parser`::

    sub = parser.add_subparsers(...)
    add_report_parser(sub)

Examples::

    basecal report --sweep pixel_std=0.1:3:8 --points 6,12,18,50 --out out/report
    basecal report --dataset datasets/demo --sweep joint_std=1e-4:1e-2:5 --out out/mine
    basecal report --level image --sweep pixel_std=0.1:1:3 --trials 200 --out out/img
    basecal report --scheduler tcp://10.0.0.5:8786 --trials 100000 --out out/big

The simulation lives in :mod:`synth.accuracy.montecarlo`, imported inside the handler
(as ``basecal generate`` does) so that the import flow ``cameras <- pipeline
<- synth`` holds for every library module.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["add_report_parser", "cmd_report", "DEFAULT_SWEEP", "DEFAULT_POINTS", "DEFAULT_TRIALS"]

#: Sweeps when neither ``--sweep`` nor ``--points`` is given.
DEFAULT_SWEEP = "pixel_std=0.1:3:8"
DEFAULT_POINTS = "6,12,18,50"
#: Trials a level by default, by level.
DEFAULT_TRIALS = {"measurement": 10_000, "image": 200}


def add_report_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``report`` sub-command to an ``argparse`` sub-parsers object.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers()`` returned.

    Returns
    -------
    argparse.ArgumentParser
        The ``report`` parser (its handler is set as ``func``).
    """
    r = subparsers.add_parser(
        "report",
        help="accuracy vs noise: Monte-Carlo sweeps, Cramer-Rao bound, baselines, HTML report",
        description="Monte-Carlo accuracy sweeps of the base-displacement estimators against the Cramer-Rao "
                    "bound; writes DIR/report.html, DIR/results.csv, DIR/results.json and PNG plots.",
    )
    r.add_argument("--sweep", action="append", default=[], metavar="NAME=LO:HI:N",
                   help="a figure to sweep (repeatable): NAME=LO:HI:N (N log-spaced levels), NAME=LO:HI:N:lin, "
                        "or NAME=V1,V2,...; NAME one of pixel_std (px), joint_std (rad), area_std_rel (fraction "
                        "of the area), n_points, displacement (scale of the displacement), image_noise_std "
                        f"(image level). Default {DEFAULT_SWEEP} and --points {DEFAULT_POINTS}")
    r.add_argument("--points", metavar="N1,N2,...", help="numbers of grid points to sweep, e.g. 6,12,18,50")
    r.add_argument("--trials", type=int, help="trials a level (default 10000 measurement, 200 image)")
    r.add_argument("--level", choices=["measurement", "image"], default="measurement",
                   help="measurement: noise on centroids, areas and joints (fast); image: render and extract "
                        "every trial (about 1.5 s a trial)")
    src = r.add_mutually_exclusive_group()
    src.add_argument("--preset", help="a named rig (default 'default', the demo rig)")
    src.add_argument("--dataset", metavar="DIR", help="take the rig (camera, robot, grid, displacement) from "
                                                     "a recorded dataset folder")
    r.add_argument("--scheduler", default="local",
                   help="'local' (default: a dask.distributed LocalCluster on all cores), 'tcp://HOST:PORT' "
                        "(a running dask scheduler), or 'inprocess'; the same seed gives the same numbers")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--chunk-size", type=int, help="trials a chunk (part of the seeding; default 1000, image 4)")
    r.add_argument("--baseline", choices=["camera", "encoders", "both", "per_point"], default="camera",
                   help="the data of the unweighted baselines (paper's Gauss-Newton, closed form); default camera")
    r.add_argument("--reference-trials", type=int,
                   help="image level: measurement-level trials a level to compare with (default 2000; 0: none)")
    r.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    r.add_argument("--out", required=True, metavar="DIR", help="output folder")
    r.set_defaults(func=cmd_report)
    return r


def cmd_report(args) -> int:
    """Handler of ``basecal report``; returns the exit status.

    Raises
    ------
    ValueError
        A bad sweep spec, preset, dataset or option (one-line message).
    """
    from synth.accuracy.report import efficiency_table, summary_lines, write_report
    from synth.accuracy import montecarlo as mc

    out = Path(args.out)
    if args.dataset is not None:
        ds = Path(args.dataset).resolve()
        if out.resolve() == ds or ds in out.resolve().parents:
            raise ValueError(f"--out {out} lies inside the input dataset; the input folder is never written to")
        rig = mc.rig_from_dataset(args.dataset)
    else:
        rig = mc.preset_rig(args.preset or "default")
    sweeps = [mc.parse_sweep(s) for s in args.sweep]
    if args.points:
        sweeps.append(mc.parse_points(args.points))
    if not sweeps:
        sweeps = [mc.parse_sweep(DEFAULT_SWEEP), mc.parse_points(DEFAULT_POINTS)]
    trials = args.trials if args.trials is not None else DEFAULT_TRIALS[args.level]
    scheduler = None if args.scheduler in ("inprocess", "none", "sync") else args.scheduler
    progress = (not args.quiet) and sys.stderr.isatty()
    t0 = time.perf_counter()
    res = mc.run_sweeps(rig, sweeps, trials=trials, level=args.level, seed=args.seed, scheduler=scheduler,
                        chunk_size=args.chunk_size, baseline_sensor=args.baseline,
                        reference_trials=args.reference_trials, progress=progress)
    paths = write_report(res.data, out)
    if not args.quiet:
        for k, sw in enumerate(res.data["sweeps"]):
            for which, what in (("t", "translation"), ("r", "rotation")):
                head, rows = efficiency_table(res.data, k, which)
                print(f"efficiency (CRLB / MSE, {what}), {sw['level']} level, {trials} trials a level:")
                w = [max(len(x) for x in col) for col in zip(head, *rows)]
                print("  ".join(h.rjust(n) for h, n in zip(head, w)))
                for row in rows:
                    print("  ".join(c.rjust(n) for c, n in zip(row, w)))
        for line in summary_lines(res.data):
            print("- " + line)
        tm = res.data["timing"]
        print(f"{tm['trials']} trials in {time.perf_counter() - t0:.1f} s "
              f"({1e3 * tm['per_trial_s']:.3g} ms a trial of compute)")
        print(f"report written to {paths['html']}")
    return 0
