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
import contextlib
import math
import signal
import sys
import time
from pathlib import Path

from synth.app.common import CLIError, number, output_path, refuse_inside

__all__ = ["add_report_parser", "cmd_report", "DEFAULT_SWEEP", "DEFAULT_POINTS", "DEFAULT_TRIALS"]

#: Sweeps when neither ``--sweep`` nor ``--points`` is given.
DEFAULT_SWEEP = "pixel_std=0.1:3:8"
DEFAULT_POINTS = "6,12,18,50"
#: Trials a level by default, by level.
DEFAULT_TRIALS = {"measurement": 10_000, "image": 200}
#: Largest number of levels of one sweep, unless --max-levels raises it.
MAX_SWEEP_LEVELS = 1000
#: Largest number of trials of a whole report (levels x trials), by level, unless --max-trials raises it
#: (about 10 minutes on one core either way: ~0.1 ms a measurement-level trial, ~1.5 s an image-level one).
MAX_TOTAL_TRIALS = {"measurement": 5_000_000, "image": 400}
#: The range of each sweep figure's levels (unit as in ``--sweep``'s help): wide, but bounded, so
#: that a typing mistake (1e9 grid points, 1e308 for a displacement) is refused rather than run.
SWEEP_BOUNDS = {"pixel_std": (0.0, 50.0), "joint_std": (0.0, 0.5), "area_std_rel": (0.0, 1.0),
                "n_points": (3, 10_000), "displacement": (0.0, 100.0), "image_noise_std": (0.0, 1.0)}
#: Seconds to wait for a dask scheduler (--scheduler tcp://...) before giving up.
SCHEDULER_TIMEOUT_S = 5.0
#: The longest --scheduler-timeout accepted, s.
MAX_SCHEDULER_TIMEOUT_S = 3600.0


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
    r.add_argument("--trials", type=number(int, minimum=1), help="trials a level (default 10000 measurement, 200 image)")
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
    r.add_argument("--seed", type=number(int, minimum=0), default=0)
    r.add_argument("--chunk-size", type=number(int, minimum=1), help="trials a chunk (part of the seeding; default 1000, image 4)")
    r.add_argument("--baseline", choices=["camera", "encoders", "both", "per_point"], default="camera",
                   help="the data of the unweighted baselines (paper's Gauss-Newton, closed form); default camera")
    r.add_argument("--reference-trials", type=number(int, minimum=0),
                   help="image level: measurement-level trials a level to compare with (default 2000; 0: none)")
    r.add_argument("--scheduler-timeout", type=number(above=0, maximum=MAX_SCHEDULER_TIMEOUT_S, unit="s"),
                   default=SCHEDULER_TIMEOUT_S, metavar="S",
                   help=f"seconds to wait for --scheduler tcp://... to answer (default {SCHEDULER_TIMEOUT_S:g})")
    r.add_argument("--max-levels", type=number(int, minimum=1), default=MAX_SWEEP_LEVELS, metavar="N",
                   help=f"refuse a sweep of more levels (default {MAX_SWEEP_LEVELS})")
    r.add_argument("--max-trials", type=number(int, minimum=1), default=None, metavar="N",
                   help="refuse a report of more trials in all, levels x trials (default "
                        + ", ".join(f"{v:,} {k}" for k, v in MAX_TOTAL_TRIALS.items()) + " level)")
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

    out = output_path(args.out)
    specs = [*args.sweep] + ([f"n_points={args.points}"] if args.points else [])
    for spec in specs:
        _check_sweep_spec(spec, args.max_levels)
    if args.dataset is not None:
        refuse_inside(out, Path(args.dataset))
        rig = mc.rig_from_dataset(args.dataset)
    else:
        rig = mc.preset_rig(args.preset or "default")
    sweeps = [mc.parse_sweep(s) for s in args.sweep]
    if args.points:
        sweeps.append(mc.parse_points(args.points))
    for spec, sw in zip(specs, sweeps):
        lo, hi = SWEEP_BOUNDS.get(sw.param, (-float("inf"), float("inf")))
        bad = [v for v in sw.values if not lo <= v <= hi]
        if bad:
            raise CLIError(f"--sweep {spec}: {sw.param} level {bad[0]:g} is outside the accepted {lo:g} to {hi:g}")
    if not sweeps:
        sweeps = [mc.parse_sweep(DEFAULT_SWEEP), mc.parse_points(DEFAULT_POINTS)]
    trials = args.trials if args.trials is not None else DEFAULT_TRIALS[args.level]
    cap = args.max_trials if args.max_trials is not None else MAX_TOTAL_TRIALS[args.level]
    total = trials * sum(len(sw.values) for sw in sweeps)
    if total > cap:
        raise CLIError(f"--trials {trials} over {sum(len(sw.values) for sw in sweeps)} levels is {total:,} trials, "
                       f"beyond the cap of {cap:,} at the {args.level} level (raise it with --max-trials N)")
    progress = (not args.quiet) and sys.stderr.isatty()
    t0 = time.perf_counter()
    with _scheduler(args.scheduler, args.scheduler_timeout) as scheduler:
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


def _check_sweep_spec(spec: str, max_levels: int) -> None:
    """Refuse a sweep of non-finite numbers, or of more than ``max_levels`` levels, before any array is made."""
    rhs = spec.partition("=")[2].strip()
    parts = rhs.split(":") if ":" in rhs else [v for v in rhs.split(",") if v.strip()]
    numbers = parts[:2] if ":" in rhs else parts
    for v in numbers:
        try:
            x = float(v)
        except ValueError:
            continue  # parse_sweep names the malformed spec
        if not math.isfinite(x):
            raise CLIError(f"--sweep {spec}: {v.strip()!r} is not a finite number")
    if ":" in rhs:
        try:
            n = int(parts[2]) if len(parts) in (3, 4) else None
        except ValueError:
            return
    else:
        n = len(parts)
    if n is not None and n > max_levels:
        raise CLIError(f"--sweep {spec}: {n:,} levels exceed the cap of {max_levels:,} (raise it with --max-levels N)")


@contextlib.contextmanager
def _sigint_held():
    """SIGINT blocked while worker processes start: they inherit the blocked signal (a Ctrl-C
    never reaches their Python, so none prints a KeyboardInterrupt traceback), and this process
    receives a Ctrl-C pressed meanwhile as soon as the block ends, then shuts the workers down."""
    if not hasattr(signal, "pthread_sigmask"):  # pragma: no cover - not POSIX
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def _scheduler(spec: str, timeout_s: float):
    """The ``scheduler`` of :func:`synth.accuracy.montecarlo.run_sweeps` for ``--scheduler``:
    None in-process, else a ``distributed.Client`` (a LocalCluster, or a scheduler reached
    within ``timeout_s``), closed afterwards."""
    if spec in ("inprocess", "none", "sync"):
        yield None
        return
    from synth.accuracy import montecarlo as mc

    close = None
    try:
        if spec == "local":
            import warnings

            with _sigint_held(), warnings.catch_warnings():  # a Ctrl-C meanwhile arrives as the block ends
                warnings.simplefilter("ignore", UserWarning)  # "Port 8787 is already in use": not the user's concern
                client, close = mc.client_for("local")
        elif spec.startswith(("tcp://", "tls://", "ws://", "wss://")):
            from distributed import Client

            try:
                client = Client(spec, timeout=f"{timeout_s}s")
            except (OSError, TimeoutError) as exc:
                raise CLIError(f"--scheduler {spec}: no dask scheduler answered within {timeout_s:g} s "
                               f"({type(exc).__name__}); start one (`dask scheduler`), raise --scheduler-timeout, "
                               "or use --scheduler local") from None
            except Exception as exc:  # something answered, but not a dask scheduler (garbage sizes, bad handshake)
                raise CLIError(f"--scheduler {spec}: what answered there is not a dask scheduler "
                               f"({type(exc).__name__}); check the address, or use --scheduler local") from None
            close = client.close
        else:
            raise CLIError(f"--scheduler {spec!r}: expected local, inprocess or tcp://HOST:PORT")
        yield client
    finally:
        if close is not None:
            with contextlib.suppress(Exception):
                close()
