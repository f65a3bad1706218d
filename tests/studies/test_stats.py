"""The crossed-design intervals cover at their level; the nested bootstrap does not."""

import math

import numpy as np
import pytest
from scipy import stats as scipy_stats

from studies import stats
from studies.report import bootstrap_interval

# the collisions per episode of our studies, roughly: most of an episode's variance is the
# scenario's difficulty that every run shares (the audit of issue 41: at least 70%)
SEED, SCENARIO, INTERACTION = 0.15, 0.6, 0.4
"""Standard deviations of the crossed random effects a_i, b_j, e_ij."""
DESIGNS = [(5, 100), (5, 500), (10, 100), (10, 500)]
DRAWS = 2000
MC_BAND = (0.93, 0.97)
"""0.95 +- 4 Monte Carlo standard errors over 2 000 draws."""


def _table(rng, seeds, scenarios, mean=1.0, shared=None):
    a = rng.normal(0, SEED, (seeds, 1))
    b = rng.normal(0, SCENARIO, (1, scenarios)) if shared is None else shared
    return mean + a + b + rng.normal(0, INTERACTION, (seeds, scenarios)), b


@pytest.mark.parametrize("seeds, scenarios", DESIGNS)
def test_the_cell_and_the_paired_difference_cover_at_their_level(seeds, scenarios):
    rng = np.random.default_rng(seeds * 1000 + scenarios)
    cell = diff = 0
    for _ in range(DRAWS):
        a, b = _table(rng, seeds, scenarios, mean=1.0)
        # B on the same scenarios, mostly as hard for it as for A, with a seed effect of its
        # own: the difference keeps a scenario term and a seed term of its own
        shared = 0.8 * b + rng.normal(0, 0.6 * SCENARIO, b.shape)
        other, _ = _table(rng, seeds, scenarios, mean=0.7, shared=shared)
        c = stats.interval(a)
        cell += c.low <= 1.0 <= c.high
        d = stats.compare(a, other).difference
        diff += d.low <= 0.3 <= d.high
    assert MC_BAND[0] <= cell / DRAWS <= MC_BAND[1]
    assert MC_BAND[0] <= diff / DRAWS <= MC_BAND[1]


@pytest.mark.parametrize("seeds, scenarios", [(5, 100), (10, 500)])
def test_the_interval_on_the_same_scenarios_covers_their_own_mean(seeds, scenarios):
    """A rerun on the same evaluation seed: the target is mu + mean(b_j) of these scenarios."""
    rng = np.random.default_rng(11)
    b = rng.normal(0, SCENARIO, (1, scenarios))  # one scenario set, every draw
    covered = 0
    for _ in range(DRAWS):
        a, _ = _table(rng, seeds, scenarios, shared=b)
        c = stats.interval(a, scenarios="same")
        covered += c.low <= 1.0 + b.mean() <= c.high
    assert MC_BAND[0] <= covered / DRAWS <= MC_BAND[1]


@pytest.mark.parametrize("seeds, scenarios", DESIGNS)
def test_the_nested_bootstrap_fails_the_same_test(seeds, scenarios):
    """Seeds, then episodes within each seed: as if each seed had scenarios of its own."""
    rng = np.random.default_rng(7)
    draws, covered = 500, 0
    for i in range(draws):
        a, _ = _table(rng, seeds, scenarios)
        lo, hi = bootstrap_interval(a, 400, seed=i)
        covered += lo <= 1.0 <= hi
    assert covered / draws < MC_BAND[0]


def test_components_and_the_variance_of_the_mean_are_unbiased():
    rng = np.random.default_rng(3)
    found = np.array(
        [[c.seed, c.scenario, c.interaction]
         for c in (stats.components(_table(rng, 10, 200)[0])[0] for _ in range(400))]
    )  # fmt: skip
    truth = np.array([SEED, SCENARIO, INTERACTION]) ** 2
    assert np.allclose(found.mean(axis=0), truth, rtol=0.1)
    c = stats.Components(0.04, 0.36, 0.16, seeds=5, scenarios=100)
    assert c.variance() == pytest.approx(0.04 / 5 + 0.36 / 100 + 0.16 / 500)


def test_a_paired_comparison_cancels_what_both_share():
    rng = np.random.default_rng(5)
    a, b = _table(rng, 5, 100, mean=1.0)
    same = a - 0.2  # B is A less 0.2 on every seed and scenario: no noise in the difference
    cmp = stats.compare(a, same)
    assert cmp.difference.estimate == pytest.approx(0.2) and cmp.difference.se < 1e-12
    assert cmp.p < 1e-10
    alone = stats.interval(a)
    assert alone.high - alone.low > 0.1  # while each cell alone is wide
    # the relative change and its interval hold the ratio of the means
    cmp = stats.compare(np.abs(a) + 0.5, np.abs(a) + 1.0)
    assert cmp.ratio_low <= cmp.ratio <= cmp.ratio_high < 0
    assert stats.compare(np.zeros((3, 4)), np.ones((3, 4))).ratio == -1.0


@pytest.mark.parametrize("seeds, scenarios", [(5, 100), (10, 500)])
def test_a_factors_ratio_contrast_covers_at_its_level(seeds, scenarios):
    """Four cells, each with its control from the same run: two at the factor's level
    (ratios 0.6, 0.7 of their controls), two at the other (0.9, 1.0), so that the contrast
    of the mean log ratios is log(0.6 * 0.7) / 2 - log(0.9 * 1.0) / 2."""
    rng = np.random.default_rng(seeds + scenarios)
    truth = (math.log(0.6 * 0.7) - math.log(0.9 * 1.0)) / 2
    hits, draws = 0, 1000
    for _ in range(draws):
        shared = rng.normal(0, SCENARIO, (1, scenarios))  # every cell's scenarios
        pairs = []
        for ratio, mean in ((0.6, 2.0), (0.7, 2.5), (0.9, 2.0), (1.0, 3.0)):
            run = rng.normal(0, SEED, (seeds, 1))  # the AIRL run cell and control start from
            control = mean + run + shared + rng.normal(0, INTERACTION, (seeds, scenarios))
            cell = ratio * (mean + run + shared) + rng.normal(0, SEED, (seeds, 1)) + rng.normal(
                0, INTERACTION, (seeds, scenarios))  # fmt: skip
            pairs.append((cell, control))
        c = stats.ratio_contrast(pairs[:2], pairs[2:])
        hits += c.difference.low <= truth <= c.difference.high
        assert c.ratio == pytest.approx(math.exp(c.difference.estimate) - 1)
    assert 0.92 <= hits / draws <= 0.98  # 0.95 +- 4 Monte Carlo standard errors


def test_holm_adjusts_in_step_down_order():
    assert stats.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert stats.holm([0.5]) == [0.5]
    assert stats.holm([0.2, 0.6, 0.9]) == pytest.approx([0.6, 1.0, 1.0])


def test_seeds_needed_grows_as_the_effect_shrinks_and_stops_at_the_scenarios():
    c = stats.Components(0.02, 0.0, 0.1, seeds=5, scenarios=100)
    big, small = stats.seeds_needed(c, 0.3), stats.seeds_needed(c, 0.1)
    assert 2 <= big < small
    # at that count the test has its power: |effect| / SE >= t + z
    se = math.sqrt(c.variance(small, 100))
    assert 0.1 / se >= 1.96 + 0.84
    shared = stats.Components(0.0, 1.0, 0.0, seeds=5, scenarios=100)
    assert stats.seeds_needed(shared, 0.1) is None  # the scenarios' term alone is wider


def test_a_table_too_small_to_separate_seeds_from_scenarios_is_an_error():
    with pytest.raises(ValueError, match="at least 2 seeds and 2 scenarios"):
        stats.interval(np.ones((1, 100)))


def test_one_run_without_a_training_seed_has_the_t_interval_of_its_scenarios():
    y = np.random.default_rng(3).poisson(0.5, size=(1, 60)).astype(float)
    c = stats.scenario_interval(y)
    expected = scipy_stats.t.interval(0.95, 59, loc=y.mean(), scale=scipy_stats.sem(y[0]))
    assert (c.low, c.high) == pytest.approx(expected)
    with pytest.raises(ValueError, match="one run"):
        stats.scenario_interval(np.ones((2, 10)))
