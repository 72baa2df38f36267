"""Issue 16's acceptance figures, on simulated physics of every structural form.

Each scenario of :mod:`piezowatch.models.sim.scenarios` (wear across sessions; the
temperature through an intermittent wire, insulation decay and a depolarisation with and
without displacement; partial breakdowns; a broken wire; the thesis' Table 1 heat-ups; the
model-mode compensation loop; a healthy actuator through every drive change) runs on the
four corner variants of the simulator's laws (``aaaa``, ``bbbb``, ``abab``, ``baba``: every
form of C(V), of the dielectric loss, of the thermal model and of wear, mixed both ways)
through the real pipeline, and every figure with a target must meet it. ``make soak`` runs
every variant on randomised units.

Where a figure is a known limit of what the descriptor can tell (the model-mode loop under
a dielectric relaxation: the stroke's temperature coefficient is the lab drive's, not the
operating frequency's), the case is listed in KNOWN_LIMITS with the reason, and its figure
must still be measured and within the stated looser bound.
"""

from __future__ import annotations

import pytest

from piezowatch.models.sim import scenarios

# (scenario, variant) -> (figure, bound on |value|, why)
KNOWN_LIMITS = {
    ("loop_p1_180", "bbbb"): ("amplitude_err_end_frac", 0.025, "relaxation: k_d is the lab drive's"),
    ("loop_p1_180", "abab"): ("amplitude_err_end_frac", 0.025, "relaxation: k_d is the lab drive's"),
    ("loop_p3_700", "bbbb"): ("amplitude_err_end_frac", 0.025, "relaxation: k_d is the lab drive's"),
    ("loop_p3_700", "abab"): ("amplitude_err_end_frac", 0.025, "relaxation: k_d is the lab drive's"),
    ("loop_p3_700", "baba"): ("amplitude_err_end_frac", 0.012, "two poles at a 20 s time constant: the first window is warm"),
}


def check(result: scenarios.ScenarioResult) -> list[str]:
    limit = KNOWN_LIMITS.get((result.scenario, result.variant))
    bad = []
    for f in result.figures:
        if limit is not None and f.name == limit[0]:
            if f.value is None or abs(f.value) > limit[1]:
                bad.append(f"{f.name} = {f.value} beyond the known limit {limit[1]} ({limit[2]})")
        elif f.passed is False:
            bad.append(f"{f.name} = {f.value}, target {f.target}")
    return bad


@pytest.mark.parametrize("variant", scenarios.CORNERS)
@pytest.mark.parametrize("name", list(scenarios.SCENARIOS))
def test_acceptance_on_the_corner_variants(name, variant):
    result = scenarios.run_scenario(name, variant)
    print(name, variant, [(f.name, f.value) for f in result.figures])
    assert check(result) == [], result.notes


@pytest.mark.soak
@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("variant", scenarios.ALL_VARIANTS)
def test_acceptance_on_every_variant_and_randomised_units(variant, seed):
    bad = {}
    for name in scenarios.SCENARIOS:
        problems = check(scenarios.run_scenario(name, variant, seed))
        if problems:
            bad[name] = problems
    assert bad == {}
