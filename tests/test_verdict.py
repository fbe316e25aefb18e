"""The verdict rule: the decision table, the reason codes and the never-a-false-SAFE property."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sutm.stages.risk import cp_lower, cp_upper, runs_needed
from sutm.stages.verdict import TubeViolation, VerdictEvidence, decide_verdict

B = 1e-3  # 1 - beta for beta = 0.999
NAMES = ("b1", "b2", "b3")


def ev(tube=True, runs=None, counts=(0, 0, 0), any_count=None, diverged=0, budget=B, **kw):
    if runs is None:
        return VerdictEvidence(tube_clear=tube, budget=budget, **kw)
    return VerdictEvidence(tube_clear=tube, budget=budget, mc_ran=True, mc_runs=runs, mc_any_count=any_count,
                           mc_obstacle_names=NAMES, mc_obstacle_counts=tuple(counts), mc_diverged=diverged, **kw)


# (evidence, verdict, codes that must appear, codes that must not)
TABLE = [
    (ev(True, 10000), "SAFE", {"tube_clear", "mc_upper_bound_within_budget"}, {"runs_diverged"}),
    (ev(True, 10000, (3, 0, 0), any_count=3), "SAFE", {"mc_upper_bound_within_budget"}, set()),
    (ev(True, 10000, (3, 0, 0), any_count=3, diverged=1), "UNVERIFIED", {"runs_diverged"}, set()),
    (ev(True, 100000, (0, 0, 0), diverged=1), "UNVERIFIED", {"runs_diverged"}, set()),
    (ev(True, 10000, (0, 0, 0), diverged=200), "UNSAFE", {"runs_diverged", "mc_lower_bound_exceeds_budget"}, set()),
    (ev(True), "UNVERIFIED", {"tube_clear", "mc_not_run"}, set()),
    (ev(True, 1000), "UNVERIFIED", {"mc_too_few_runs"}, set()),
    (ev(True, 2994), "UNVERIFIED", {"mc_too_few_runs"}, set()),
    (ev(True, 2995), "SAFE", {"mc_upper_bound_within_budget"}, set()),
    (ev(True, 10000, (10, 0, 0), any_count=10), "UNVERIFIED", {"mc_upper_bound_exceeds_budget"}, set()),
    (ev(True, 10000, (7, 0, 0), any_count=7), "UNVERIFIED", {"mc_upper_bound_exceeds_budget"}, set()),
    (ev(True, 10000, (25, 0, 0), any_count=25), "UNSAFE", {"mc_lower_bound_exceeds_budget"}, set()),
    (ev(True, 10000, (612, 0, 0), any_count=612), "UNSAFE", {"mc_lower_bound_exceeds_budget"}, set()),
    (ev(False), "UNSAFE", {"tube_violated", "mc_not_run"}, {"tube_clear"}),
    (ev(False, 10000), "UNSAFE", {"tube_violated", "mc_upper_bound_within_budget"}, set()),
    (ev(False, 10000, (612, 0, 0), any_count=612), "UNSAFE", {"tube_violated", "mc_lower_bound_exceeds_budget"},
     set()),
    # only per-building counts: the any-building count is bounded by their sum (upper) and max (lower)
    (ev(True, 10000, (2, 1, 1)), "SAFE", {"mc_upper_bound_within_budget"}, set()),
    (ev(True, 10000, (4, 4, 4)), "UNVERIFIED", {"mc_upper_bound_exceeds_budget"}, set()),
    (ev(True, 10000, (8, 8, 8)), "UNVERIFIED", {"mc_upper_bound_exceeds_budget"}, set()),
    (ev(True, 10000, (30, 0, 0)), "UNSAFE", {"mc_lower_bound_exceeds_budget"}, set()),
    (ev(True, 10000, error="lc: covariance became NaN at t = 3 s"), "ERROR", {"stage_error"}, {"tube_clear"}),
    (ev(True, 10000, variance_ratio={"y": (1.4, 1.46), "x": (1.0, 1.05)}), "SAFE", {"lc_optimistic"}, set()),
    (ev(True, 10000, variance_ratio={"x": (1.0, 1.05)}), "SAFE", set(), {"lc_optimistic"}),
    (ev(True, 300, budget=0.01), "SAFE", {"mc_upper_bound_within_budget"}, set()),
    (ev(True, 298, budget=0.01), "UNVERIFIED", {"mc_too_few_runs"}, set()),
]


@pytest.mark.parametrize("e,verdict,must,mustnot", TABLE)
def test_decision_table(e, verdict, must, mustnot):
    v = decide_verdict(e)
    assert v.verdict == verdict, v.reasons
    assert must <= set(v.codes) and not (mustnot & set(v.codes))
    for code, sentence in v.reasons:
        assert code.isidentifier() and sentence and "\n" not in sentence
    json.dumps(v.verification)  # plain data


def test_reason_sentences_carry_the_numbers():
    v = decide_verdict(ev(True))
    assert f"{runs_needed(B):,}" in dict(v.reasons)["mc_not_run"]
    v = decide_verdict(ev(True, 1000))
    assert "2,995" in dict(v.reasons)["mc_too_few_runs"]
    v = decide_verdict(ev(True, 10000, (7, 0, 0), any_count=7))
    s = dict(v.reasons)["mc_upper_bound_exceeds_budget"]
    assert "7 of 10,000" in s and "b1: 7" in s and "runs would be needed" in s
    v = decide_verdict(ev(False, tube_violations=(TubeViolation("b23", 23.0, 31.0),)))
    assert "b23 from 23.0 s to 31.0 s" in dict(v.reasons)["tube_violated"]
    v = decide_verdict(ev(True, 10000, (612, 3, 0), any_count=614, plan="replanned"))
    ver = v.verification
    assert ver["plan"] == "replanned" and ver["runs"] == 10000 and ver["collision_probability"] == 0.0614
    assert ver["upper95"] == pytest.approx(cp_upper(614, 10000)) and ver["lower95"] == pytest.approx(cp_lower(614, 10000))
    assert set(ver["per_obstacle"]) == {"b1", "b2"} and ver["per_obstacle"]["b1"]["count"] == 612


@pytest.mark.parametrize("bad", [
    dict(budget=0.0), dict(budget=1.0), dict(budget=float("nan")), dict(plan="other"),
    dict(runs=0), dict(runs=100, counts=(101, 0, 0)), dict(runs=100, counts=(5, 0, 0), any_count=3),
    dict(runs=100, counts=(5, 5, 0), any_count=11), dict(runs=100, diverged=101), dict(runs=100, counts=(-1, 0, 0)),
])
def test_inconsistent_evidence_is_rejected(bad):
    with pytest.raises(ValueError):
        decide_verdict(ev(True, **({"runs": 1000} | bad)))


@st.composite
def evidence(draw):
    tube = draw(st.booleans())
    budget = draw(st.sampled_from([1e-4, 1e-3, 3e-3, 0.01, 0.1, 0.5]))
    if not draw(st.booleans()):
        return ev(tube, budget=budget)
    n = draw(st.integers(1, 200000))
    counts = tuple(draw(st.integers(0, n)) for _ in NAMES)
    lo, hi = max(counts), min(sum(counts), n)
    any_count = draw(st.one_of(st.none(), st.integers(lo, hi)))
    diverged = draw(st.one_of(st.just(0), st.integers(0, n)))
    return ev(tube, n, counts, any_count=any_count, diverged=diverged, budget=budget)


@settings(max_examples=300, deadline=None)
@given(evidence())
def test_never_a_false_safe(e):
    v = decide_verdict(e)
    assert v.verdict in ("SAFE", "UNSAFE", "UNVERIFIED")
    if v.verdict == "SAFE":
        assert e.tube_clear and e.mc_ran and e.mc_diverged == 0
        k = e.mc_any_count if e.mc_any_count is not None else min(sum(e.mc_obstacle_counts), e.mc_runs)
        assert k / e.mc_runs <= e.budget  # no MC fraction above the budget
        assert max(e.mc_obstacle_counts) / e.mc_runs <= e.budget
        assert cp_upper(k, e.mc_runs) <= e.budget
    if not e.tube_clear:
        assert v.verdict == "UNSAFE"
    if e.tube_clear and e.mc_ran and v.verdict == "UNSAFE":
        assert "mc_lower_bound_exceeds_budget" in v.codes


def test_adapters_from_stage_arrays():
    import numpy as np

    from sutm.stages.verdict import tube_violations, variance_ratio

    v = tube_violations(("a", "b23", "c"), [np.nan, 23.0, np.nan], [np.nan, 31.0, np.nan])
    assert v == (TubeViolation("b23", 23.0, 31.0),)
    t = np.array([0.0, 1.0, 2.0, 3.0])
    rel = np.array([[np.nan, 5.0, 0.0], [0.1, 0.3, 0.0], [0.05, 0.4, 0.0], [0.0, 0.2, 0.01]])
    ci = np.full((4, 3), 0.03)
    r = variance_ratio(("x", "y", "vx"), rel, ci, t=t, settle_time=1.0)
    assert set(r) == {"x", "y"}
    assert r["y"] == pytest.approx((1.4, 1.43)) and r["x"] == pytest.approx((1.1, 1.13))
    d = decide_verdict(ev(True, 10000, variance_ratio=r))
    assert d.verdict == "SAFE" and d.codes.count("lc_optimistic") == 2


def test_optimism_reason_names_the_selected_propagation():
    """A sigma-point tube whose variance the MC exceeds is reported as the sigma point's optimism, not LC's."""
    from sutm.stages.verdict import VerdictEvidence, decide_verdict

    common = dict(tube_clear=True, budget=1e-3, plan="declared", mc_ran=True, mc_runs=10_000, mc_any_count=0,
                  variance_ratio={"y": (1.3, 1.4)})
    lc = dict(decide_verdict(VerdictEvidence(**common)).reasons)["lc_optimistic"]
    sp = dict(decide_verdict(VerdictEvidence(**common, propagation="sigma point")).reasons)["lc_optimistic"]
    assert lc.startswith("LC underestimates the y variance: MC/LC = 1.3")
    assert sp.startswith("sigma point underestimates the y variance: MC/sigma point = 1.3")


def test_a_rate_at_the_budget_says_more_runs_cannot_certify_it():
    """3 of 3,000 against a 0.1 % budget: 3/3000 is within round-off of the budget, no finite
    number of runs bounds it below; the reason says so (it printed 2**40 runs) and no runs_needed
    figure is given."""
    from sutm.stages.verdict import _runs_at_rate

    assert _runs_at_rate(3 / 3000, 1e-3) is None and _runs_at_rate(1 / 3000, 1e-3) > 3000
    v = decide_verdict(ev(runs=3000, any_count=3, counts=(3, 0, 0)))
    msg = dict(v.reasons)["mc_upper_bound_exceeds_budget"]
    assert "more runs would not certify it" in msg and "1,099,511,627,776" not in msg
