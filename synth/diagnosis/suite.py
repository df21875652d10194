"""The diagnosis checked on withheld effects: generate, diagnose blind, score.

:func:`suite_cases` lists the cases: every effect of the vocabulary on its own
(:data:`DRAWS` random draws in its realistic range), pairs of effects, no
effect, and effects outside the vocabulary (``decentred_lens``,
``sensor_skew``). :func:`run_suite` generates each case's dataset with the
wide-field rig :func:`suite_config` (the effect is recorded only in
``truth.json``), runs :func:`synth.diagnosis.diagnose.diagnose` on it without
``truth.json`` (the file is moved aside while it runs), and scores:

* single effect: top-1 (``verdict[0]`` is the effect);
* pair: both effects in the top 2 (of the verdict, else of the ranking);
* none: empty verdict;
* out of vocabulary: left unexplained (``unexplained >= 0.5``, or an empty
  verdict with a non-null ``first_stage``);
* the median held-out shrink over the single-effect cases (0 where the
  verdict is empty).

The reduced suite (``reduced=True``, what CI runs) has one case of each
effect at a typical size (the middle of its realistic range), one pair, one
none and one out-of-vocabulary case, on 2 x 16 frames.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cameras.transforms import make_T
from synth.diagnosis.diagnose import diagnose
from synth.effects import OUT_OF_VOCABULARY, VOCABULARY, CameraTilt, Effect
from synth.generate import GeneratorConfig, generate_to_folder

__all__ = ["SuiteCase", "suite_config", "suite_grid", "suite_cases", "run_case", "run_suite", "summarise",
           "typical", "DRAWS", "PAIRS", "NONES", "TARGETS", "format_table"]

#: Random draws of every single effect.
DRAWS = 3
#: Two-effect cases, and no-effect cases.
PAIRS = 6
NONES = 5
#: Out-of-vocabulary draws of each such effect.
OOV_DRAWS = 2
#: The "done when" figures of issue 13.
TARGETS = {"top1_single": 0.90, "empty_none": 0.90, "median_shrink": 0.70, "top2_pairs": 0.70, "oov_unexplained": 1.0}
#: Sizes of the out-of-vocabulary effects in the suite, ``|value|`` ranges (random sign): large enough to
#: leave a gap the stages see (an effect too small to see tests nothing), from a strongly decentred lens and a
#: visibly skewed sensor.
OOV_SIZES = {"decentred_lens": {"p1": (5e-3, 1e-2), "p2": (5e-3, 1e-2)}, "sensor_skew": {"angle": (0.0070, 0.0175)}}

#: The camera of the suite's rig: 600 mm above the base plane, looking down (depths 400-540 mm).
SUITE_T_BASE_CAMERA = make_T(np.diag([1.0, -1.0, -1.0]), [270.0, 0.0, 600.0])


def suite_grid(n_points: int = 32) -> np.ndarray:
    """A 4 x 4 x 2 (32 points) or 4 x 2 x 2 (16) lattice filling x 160..380, y -90..90, z 60..200 mm.

    Seen from :data:`SUITE_T_BASE_CAMERA` it covers most of the 640 x 480 image
    at the nearest layer and leaves a margin of about 40 px for a 3 deg tilt.
    """
    ny = 4 if n_points >= 32 else 2
    xs, ys, zs = np.linspace(160, 380, 4), np.linspace(-90, 90, ny), np.linspace(60, 200, 2)
    return np.array([[x, y, z] for z in zs for y in ys for x in xs])[:n_points]


def suite_config(effects=(), seed: int = 0, n_points: int = 32, name: str = "suite"):
    """The generator configuration of a suite case: the wide-field rig (targets over most of the image)."""
    grid = suite_grid(n_points)
    return GeneratorConfig(n_points=len(grid), seed=seed, grid=grid, T_base_camera=SUITE_T_BASE_CAMERA.copy(),
                           effects=tuple(effects), name=name)


def typical(cls) -> Effect:
    """An effect at a typical size: every parameter in the middle of its realistic range (positive)."""
    if cls is CameraTilt:
        lo, hi = cls.TILT_RANGE
        return cls(rx=0.5 * (lo + hi) / np.sqrt(2), ry=0.5 * (lo + hi) / np.sqrt(2))
    return cls(**{p.name: 0.5 * sum(p.realistic) for p in cls.params})


def _draw_oov(name: str, rng: np.random.Generator) -> Effect:
    sizes = OOV_SIZES[name]
    return OUT_OF_VOCABULARY[name](**{k: float(rng.uniform(*v) * rng.choice([-1.0, 1.0])) for k, v in sizes.items()})


@dataclass(frozen=True)
class SuiteCase:
    """One dataset of the suite."""

    case_id: str
    kind: str  # "single", "pair", "none", "oov"
    effects: tuple
    seed: int


def suite_cases(seed: int = 0, reduced: bool = False) -> list[SuiteCase]:
    """The cases, deterministic for a seed."""
    rng = np.random.default_rng(seed)
    vocab = sorted(VOCABULARY)
    out = []
    if reduced:
        for k, name in enumerate(vocab):
            out.append(SuiteCase(f"single-{name}", "single", (typical(VOCABULARY[name]),), 1000 + k))
        out.append(SuiteCase("pair-camera_tilt+target_radius_error", "pair",
                             (typical(VOCABULARY["camera_tilt"]), typical(VOCABULARY["target_radius_error"])), 2000))
        out.append(SuiteCase("none-0", "none", (), 3000))
        skew = OUT_OF_VOCABULARY["sensor_skew"](angle=float(np.mean(OOV_SIZES["sensor_skew"]["angle"])))
        out.append(SuiteCase("oov-sensor_skew", "oov", (skew,), 4000))
        return out
    for name in vocab:
        for k in range(DRAWS):
            out.append(SuiteCase(f"single-{name}-{k}", "single", (VOCABULARY[name].draw(rng),), int(rng.integers(1 << 30))))
    for k in range(PAIRS):
        a, b = rng.choice(len(vocab), 2, replace=False)
        pair = tuple(VOCABULARY[vocab[i]].draw(rng) for i in sorted((a, b)))
        out.append(SuiteCase(f"pair-{pair[0].name}+{pair[1].name}-{k}", "pair", pair, int(rng.integers(1 << 30))))
    for k in range(NONES):
        out.append(SuiteCase(f"none-{k}", "none", (), int(rng.integers(1 << 30))))
    for name in sorted(OUT_OF_VOCABULARY):
        for k in range(OOV_DRAWS):
            out.append(SuiteCase(f"oov-{name}-{k}", "oov", (_draw_oov(name, rng),), int(rng.integers(1 << 30))))
    return out


def _hidden_truth(folder: Path):
    """A context manager that moves ``truth.json`` aside while the diagnosis runs (it must not need it)."""
    import contextlib

    @contextlib.contextmanager
    def cm():
        t, aside = folder / "truth.json", folder.parent / f".{folder.name}.truth.json"
        moved = t.exists()
        if moved:
            os.replace(t, aside)
        try:
            yield
        finally:
            if moved:
                os.replace(aside, t)
    return cm()


def run_case(case: SuiteCase, work: Path, n_points: int = 32) -> dict:
    """Generate one case, diagnose it blind, score it; returns the table row."""
    folder = work / case.case_id
    t0 = time.perf_counter()
    generate_to_folder(folder, suite_config(case.effects, case.seed, n_points, case.case_id), overwrite=True)
    t1 = time.perf_counter()
    with _hidden_truth(folder):
        d = diagnose(folder)
    t2 = time.perf_counter()
    truth = [e.name for e in case.effects]
    verdict = [e.name for e in d.effects()]
    ranking = [c.fit.name for c in d.candidates if "+" not in c.fit.name]
    top2 = (verdict + [r for r in ranking if r not in verdict])[:2]
    ok = {
        "single": bool(verdict[:1] == truth[:1]),
        "pair": bool(set(truth) <= set(top2)),
        "none": not verdict,
        "oov": bool(d.unexplained >= 0.5 or (not verdict and d.first_stage is not None)),
    }[case.kind]
    shrink = d.verdict[0].shrink if d.verdict else 0.0
    return {"case": case.case_id, "kind": case.kind, "truth": truth,
            "params": [e.values() for e in case.effects], "verdict": verdict, "top2": top2,
            "first_stage": d.first_stage, "unexplained": d.unexplained, "shrink": shrink, "ok": ok,
            "generate_s": t1 - t0, "diagnose_s": t2 - t1}


def summarise(rows: list[dict]) -> dict:
    """The suite's figures against :data:`TARGETS`."""
    def rate(kind):
        r = [x["ok"] for x in rows if x["kind"] == kind]
        return (float(np.mean(r)) if r else None), len(r)

    single = [x["shrink"] for x in rows if x["kind"] == "single"]
    figures = {
        "top1_single": rate("single"),
        "empty_none": rate("none"),
        "median_shrink": ((float(np.median(single)) if single else None), len(single)),
        "top2_pairs": rate("pair"),
        "oov_unexplained": rate("oov"),
    }
    return {k: {"value": v, "n": n, "target": TARGETS[k], "met": v is not None and v >= TARGETS[k]}
            for k, (v, n) in figures.items()}


def format_table(rows: list[dict], summary: dict) -> str:
    """The cases and the figures as text."""
    lines = [f"{'case':44s} {'verdict':40s} {'first stage':13s} {'shrink':>6s} {'unexpl':>6s} ok  time s"]
    for r in rows:
        lines.append(f"{r['case'][:44]:44s} {'+'.join(r['verdict']) or '-':40.40s} {str(r['first_stage']):13s} "
                     f"{r['shrink']:6.2f} {r['unexplained']:6.2f} {'yes' if r['ok'] else 'NO '} "
                     f"{r['generate_s'] + r['diagnose_s']:6.1f}")
    lines.append("")
    for k, v in summary.items():
        val = "-" if v["value"] is None else f"{v['value']:.2f}"
        lines.append(f"{k:16s} {val:>6s} over {v['n']:2d} cases (target >= {v['target']:.2f}): "
                     f"{'met' if v['met'] else 'NOT met'}")
    return "\n".join(lines)


def _run_one(args) -> dict:
    case, work, n_points, keep = args
    row = run_case(case, Path(work), n_points)
    if not keep:
        shutil.rmtree(Path(work) / case.case_id, ignore_errors=True)
    return row


def run_suite(out: str | os.PathLike, *, seed: int = 0, reduced: bool = False, progress=None,
              keep_data: bool = False, workers: int = 1) -> dict:
    """Run the suite; writes ``out/suite.json`` and ``out/suite.txt``; returns ``{"rows", "summary"}``.

    Parameters
    ----------
    out : path-like
        Output folder (the cases' datasets go to ``out/cases/`` and are removed unless ``keep_data``).
    seed : int
    reduced : bool
        The CI form (one case of each effect, 2 x 16 frames).
    progress : callable, optional
        ``progress(row)`` after each case.
    workers : int
        Cases run in this many fresh worker processes (spawned: each has its
        own renderer); the rows come back in the cases' order whatever the
        scheduling, so the results do not depend on it.
    """
    out = Path(out)
    work = out / "cases"
    work.mkdir(parents=True, exist_ok=True)
    jobs = [(case, str(work), 16 if reduced else 32, keep_data) for case in suite_cases(seed, reduced)]
    rows: list = [None] * len(jobs)
    if workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(_run_one, job): k for k, job in enumerate(jobs)}
            for fut in as_completed(futures):
                rows[futures[fut]] = fut.result()
                if progress is not None:
                    progress(rows[futures[fut]])
    else:
        for k, job in enumerate(jobs):
            rows[k] = _run_one(job)
            if progress is not None:
                progress(rows[k])
    summary = summarise(rows)
    doc = {"seed": seed, "reduced": reduced, "rows": rows, "summary": summary}
    (out / "suite.json").write_text(json.dumps(doc, indent=1) + "\n")
    (out / "suite.txt").write_text(format_table(rows, summary) + "\n")
    if not keep_data:
        shutil.rmtree(work, ignore_errors=True)
    return doc
