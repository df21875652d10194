"""Helpers shared by the benchmark scripts: a table on stdout and JSON on disk.

Every script writes ``benchmarks/results/NAME.json``: its rows, and its
*figures*, the numbers that ``benchmarks/run_all.py`` gathers into the one
table ``benchmarks/results.json``. A figure (:func:`figure`) is a value with
its unit, the peer or limit it is compared with, the ratio to it, and the
target, met or not.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
ROOT = Path(__file__).resolve().parent.parent

#: How a figure is compared with its target.
OPS = {"<=": lambda a, b: a <= b, "<": lambda a, b: a < b, ">=": lambda a, b: a >= b, ">": lambda a, b: a > b}


def as_basecal_process() -> bool:
    """Time this benchmark's in-process work under the settings ``basecal`` starts its process with
    (:func:`synth.app.runtime.retain_freed_memory`: the C allocator keeps freed image buffers), so that
    it measures what the command does; returns whether they took."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from synth.app.runtime import retain_freed_memory

    return retain_freed_memory()


def machine() -> dict:
    return {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def figure(name: str, value: float, unit: str, *, peer: str | None = None, peer_value: float | None = None,
           ratio: float | None = None, target: tuple | None = None, note: str | None = None,
           device: str = "cpu") -> dict:
    """One figure of the table.

    Parameters
    ----------
    name : str
        What is measured.
    value : float
        The figure, in ``unit``.
    peer, peer_value : str, float, optional
        What it is compared with (a peer tool, a physical or statistical limit)
        and that one's value in the same unit.
    ratio : float, optional
        ``value / peer_value`` unless given.
    target : (of, op, limit), optional
        The target: ``of`` is ``"value"`` or ``"ratio"``, ``op`` one of
        ``<=, <, >=, >``; e.g. ``("ratio", "<=", 1.3)``. None: reported only.
    note : str, optional
    device : str
        Where it was measured (``"cpu"``: this machine's cores; a GPU figure
        names the GPU).

    Returns
    -------
    dict
        ``name, value, unit, peer, peer_value, ratio, target, met, note, device``;
        ``met`` is None without a target or when the figure could not be measured (NaN).
    """
    value = float(value) if value is not None else math.nan
    if ratio is None and peer_value is not None and peer_value != 0 and math.isfinite(float(peer_value)):
        ratio = value / float(peer_value)
    met = None
    tgt = None
    if target is not None:
        of, op, limit = target
        if of not in ("value", "ratio") or op not in OPS:
            raise ValueError(f"target must be ('value'|'ratio', op, limit), got {target!r}")
        x = value if of == "value" else ratio
        tgt = {"of": of, "op": op, "limit": float(limit), "text": f"{'' if of == 'value' else 'ratio '}{op} {limit:g}"
               + (f" {unit}" if of == "value" and unit not in ("", "x") else "")}
        met = None if x is None or not math.isfinite(x) else bool(OPS[op](x, float(limit)))
    return {"name": name, "value": value, "unit": unit, "peer": peer,
            "peer_value": None if peer_value is None else float(peer_value),
            "ratio": None if ratio is None else float(ratio), "target": tgt, "met": met, "note": note,
            "device": device}


def report(name: str, rows: list[dict], columns: list[str], extra: dict | None = None,
           figures: list[dict] | None = None) -> Path:
    """Print ``rows`` as a table (and the figures) and write ``benchmarks/results/NAME.json``."""
    if rows:
        print_table(rows, columns)
    if figures:
        print()
        print_figures(figures)
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = RESULTS / f"{name}.json"
    body = {"benchmark": name, "machine": machine(), "rows": rows, **(extra or {})}
    if figures is not None:
        body["figures"] = figures
    out.write_text(json.dumps(body, indent=1) + "\n")
    print(f"written {out}")
    return out


def print_table(rows: list[dict], columns: list[str]) -> None:
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in columns]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).rjust(w) for c, w in zip(columns, widths)))


FIGURE_COLUMNS = ("name", "value", "unit", "peer", "peer_value", "ratio", "target", "met")


def figure_cells(f: dict) -> dict:
    """A figure as the table's text cells."""
    met = f.get("met")
    v = f.get("value")
    return {"name": f["name"], "value": "" if isinstance(v, float) and math.isnan(v) else _fmt(v),
            "unit": f.get("unit") or "",
            "peer": f.get("peer") or "", "peer_value": _fmt(f.get("peer_value")) if f.get("peer_value") is not None else "",
            "ratio": _fmt(f.get("ratio")) if f.get("ratio") is not None else "",
            "target": (f.get("target") or {}).get("text", "reported"),
            "met": {True: "yes", False: "NO", None: "-"}[met]}


def print_figures(figs: list[dict]) -> None:
    """The figures as a table: name, value, unit, peer, its value, ratio, target, met."""
    print_table([figure_cells(f) for f in figs], list(FIGURE_COLUMNS))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if v is None:
        return ""
    return str(v)


# --------------------------------------------------------------------------- shared set-up


def add_dataset_flag(ap, points: int = 50) -> None:
    """``--dataset DIR`` (a generated folder to reuse) and ``--points`` for the one generated otherwise."""
    ap.add_argument("--dataset", type=Path, help="reuse this dataset folder (default: generate one, seed 11)")
    ap.add_argument("--points", type=int, default=points, help=f"grid points of the generated folder (default {points})")


@contextlib.contextmanager
def bench_dataset(path: Path | None, points: int = 50, seed: int = 11):
    """The dataset folder to measure on: ``path``, or a 2 x ``points``-frame 640 x 480
    folder generated into a temporary directory (removed afterwards)."""
    if path is not None:
        if not (Path(path) / "dataset.json").exists():
            raise SystemExit(f"{path}: no dataset.json")
        yield Path(path)
        return
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from synth.generate import GeneratorConfig, generate_to_folder

    with tempfile.TemporaryDirectory(prefix="basecal-bench-") as tmp:
        ds = Path(tmp) / "ds"
        generate_to_folder(ds, GeneratorConfig(n_points=points, seed=seed))
        yield ds


def basecal_command() -> list[str]:
    """How to start ``basecal`` as a user does: the console script beside this Python, else ``-m``."""
    exe = Path(sys.executable).with_name("basecal")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "synth.app.cli"]


def bench_env() -> dict:
    """The environment the timed processes run in: this one, with Python's bytecode cached
    (as after an install: ``PYTHONPYCACHEPREFIX`` in a folder of the temporary directory,
    so the working tree gets none) even where ``PYTHONDONTWRITEBYTECODE`` is set, as it is
    in this workplace: recompiling basecal's ~70 modules costs every start 0.15 s."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.setdefault("PYTHONPYCACHEPREFIX", str(Path(tempfile.gettempdir()) / "basecal-bench-pycache"))
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    return env


def timed_process(cmd: list[str], *, env: dict | None = None, ok: tuple = (0,)) -> dict:
    """Run ``cmd`` to completion: wall seconds, CPU seconds (user + system, the
    process and every process it waited for) and peak resident memory (MiB, the
    largest of them), measured by a small wrapper process so that each run is
    counted alone. An exit status outside ``ok`` raises."""
    wrapper = ("import json, resource, subprocess, sys, time\n"
               "t = time.perf_counter()\n"
               "p = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)\n"
               "wall = time.perf_counter() - t\n"
               "r = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
               "print(json.dumps({'rc': p.returncode, 'wall_s': wall, 'cpu_s': r.ru_utime + r.ru_stime,\n"
               "                  'peak_rss_mib': r.ru_maxrss / 1024.0, 'stderr': p.stderr[-2000:]}))\n")
    p = subprocess.run([sys.executable, "-c", wrapper, *cmd], capture_output=True, text=True,
                       env=bench_env() if env is None else env, cwd=str(ROOT))
    if p.returncode != 0:
        raise RuntimeError(f"wrapper failed: {p.stderr.strip()}")
    out = json.loads(p.stdout.strip().splitlines()[-1])
    if out["rc"] not in ok:
        raise RuntimeError(f"{' '.join(cmd)} exited {out['rc']}: {out['stderr'].strip()}")
    return out


def median(xs) -> float:
    xs = sorted(xs)
    n = len(xs)
    return float(xs[n // 2]) if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def now() -> float:
    return time.perf_counter()
