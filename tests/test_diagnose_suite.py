"""The diagnosis on withheld effects, in the reduced form CI runs: one case of each effect of the vocabulary
at a typical size, a pair, no effect, and one effect outside the vocabulary, each generated, then diagnosed
with its truth.json moved aside. The full suite (3 random sizes of each effect, 6 pairs, 5 none, 4 out of the
vocabulary) is ``benchmarks/bench_diagnose.py``."""

from __future__ import annotations

import json

import pytest

from synth.diagnosis.suite import TARGETS, run_suite
from synth.effects import VOCABULARY

pytestmark = [pytest.mark.render, pytest.mark.slow]


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    return run_suite(tmp_path_factory.mktemp("suite"), reduced=True, workers=2)


def test_every_effect_has_a_case(suite):
    singles = {r["truth"][0] for r in suite["rows"] if r["kind"] == "single"}
    assert singles == set(VOCABULARY)
    assert {r["kind"] for r in suite["rows"]} == {"single", "pair", "none", "oov"}


@pytest.mark.parametrize("figure", sorted(TARGETS))
def test_targets_met(suite, figure):
    v = suite["summary"][figure]
    misses = [(r["case"], r["verdict"], r["first_stage"]) for r in suite["rows"] if not r["ok"]]
    assert v["met"], (figure, v, misses)


def test_rows_are_written(suite, tmp_path):
    assert json.loads(json.dumps(suite))["rows"][0]["diagnose_s"] > 0
