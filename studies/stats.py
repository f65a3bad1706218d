r"""Intervals, comparisons and power for the studies' crossed design: seeds x scenarios.

Every run of a study is evaluated on the same scenarios (the evaluation seed draws them,
whatever the training seed or the method), so an outcome is

    Y_ij = mu + a_i + b_j + e_ij,    i = 1..S training seeds,  j = 1..E scenarios,

with a_i ~ (0, s_a^2) the training run, b_j ~ (0, s_b^2) the scenario's difficulty, shared
by every run, and e_ij ~ (0, s_e^2) their interaction: crossed random effects, not seeds
with scenarios nested in them. The question a cell's interval answers is *what a new
training run on new scenarios gives on average*: mu, whose estimate, the grand mean, has

    Var(Y..) = s_a^2 / S + s_b^2 / E + s_e^2 / (S E).

The two-way ANOVA mean squares estimate it without bias, E[MS_A] = s_e^2 + E s_a^2,
E[MS_B] = s_e^2 + S s_b^2, E[MS_E] = s_e^2, so V = (MS_A + MS_B - MS_E) / (S E) (each
component clipped at 0); the interval is Y.. +- t_nu sqrt(V), with nu the Satterthwaite
degrees of freedom of that combination of mean squares: with 5 seeds and the seed term
dominant it is about 4, where a percentile bootstrap over the seeds acts as if it were
infinite. A paired comparison (method against method, cell against control, on the same
seeds and scenarios) is the same interval of the differences D_ij = Y^A_ij - Y^B_ij, in
which what the two share (the scenario, an AIRL run both start from) cancels.
``tests/studies/test_stats.py`` measures the coverage of both by simulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats as scipy_stats

LEVEL = 0.95
"""The intervals' level."""
POWER = 0.8
"""The power a study's seed count is sized for."""


@dataclass(frozen=True)
class Components:
    """The variance components of a crossed seeds x scenarios table, and its design."""

    seed: float
    """s_a^2: between training runs."""
    scenario: float
    """s_b^2: between scenarios, shared by every run."""
    interaction: float
    """s_e^2: a run's outcome on a scenario beyond the two."""
    seeds: int
    """S, the training seeds of the table."""
    scenarios: int
    """E, the scenarios of the table."""

    def variance(self, seeds: int | None = None, scenarios: int | None = None) -> float:
        """Var of the grand mean over ``seeds`` x ``scenarios`` (default: the table's)."""
        s = self.seeds if seeds is None else seeds
        e = self.scenarios if scenarios is None else scenarios
        return self.seed / s + self.scenario / e + self.interaction / (s * e)


@dataclass(frozen=True)
class Interval:
    """An estimate with its interval: what a new training run on new scenarios gives."""

    estimate: float
    low: float
    high: float
    se: float
    """Its standard error, sqrt(V)."""
    df: float
    """The Satterthwaite degrees of freedom of V (inf where V is exactly known)."""
    components: Components


def components(y: np.ndarray) -> tuple[Components, float]:
    """The variance components of ``y`` [S, E] and the Satterthwaite df of V.

    Two-way ANOVA without replication; a component whose estimate is negative is 0, and V
    is then the combination of mean squares that remains.
    """
    y = np.asarray(y, dtype=float)
    if y.ndim != 2 or min(y.shape) < 2:
        raise ValueError(f"a crossed table needs at least 2 seeds and 2 scenarios, got {y.shape}")
    s, e = y.shape
    grand, rows, cols = y.mean(), y.mean(axis=1), y.mean(axis=0)
    ms_a = e * ((rows - grand) ** 2).sum() / (s - 1)
    ms_b = s * ((cols - grand) ** 2).sum() / (e - 1)
    resid = y - rows[:, None] - cols[None, :] + grand
    ms_e = (resid**2).sum() / ((s - 1) * (e - 1))
    seed, scenario = max(0.0, (ms_a - ms_e) / e), max(0.0, (ms_b - ms_e) / s)
    # V = c_a MS_A + c_b MS_B + c_e MS_E, in the mean squares its kept components use
    c_a, c_b = float(seed > 0), float(scenario > 0)
    coef = np.array([c_a, c_b, 1.0 - c_a - c_b]) / (s * e)
    ms = np.array([ms_a, ms_b, ms_e])
    dof = np.array([s - 1, e - 1, (s - 1) * (e - 1)], dtype=float)
    v = float(coef @ ms)
    terms = ((coef * ms) ** 2 / dof).sum()
    df = v**2 / terms if terms > 0 else math.inf
    return Components(seed, scenario, ms_e, s, e), df


def interval(y: np.ndarray, level: float = LEVEL, *, scenarios: str = "new") -> Interval:
    """The mean of ``y`` [S seeds, E scenarios] and its Satterthwaite-t interval.

    ``scenarios``: ``new``, what a new training run gives on new scenarios (the default,
    the question of our tables); ``same``, on these very scenarios, whose mean mu + b. is
    then the target: Var = s_a^2 / S + s_e^2 / (S E) = E[MS_A] / (S E), the t interval of
    the seeds' means on S - 1 degrees of freedom (a rerun of the study on its own
    evaluation seed). A constant table (every outcome the same) has a zero-width interval.
    """
    if scenarios not in ("new", "same"):
        raise ValueError(f"scenarios must be 'new' or 'same', got {scenarios!r}")
    comp, df = components(y)
    if scenarios == "same":
        seed_means = np.asarray(y, dtype=float).mean(axis=1)
        var, df = seed_means.var(ddof=1) / len(seed_means), float(len(seed_means) - 1)
        comp = Components(comp.seed, 0.0, comp.interaction, comp.seeds, comp.scenarios)
    else:
        var = comp.variance()
    se = math.sqrt(var)
    mean = float(np.mean(y))
    half = float(scipy_stats.t.ppf(0.5 + level / 2, df)) * se if se > 0 else 0.0
    return Interval(mean, mean - half, mean + half, se, df, comp)


def scenario_interval(y: np.ndarray, level: float = LEVEL) -> Interval:
    """The mean of a policy with no training seed (the expert) and its t interval.

    ``y`` [1, E]: one run, so the only variation is the scenarios', Var = s_b^2 / E, the t
    interval of the scenarios' outcomes on E - 1 degrees of freedom.
    """
    y = np.asarray(y, dtype=float)
    if y.ndim != 2 or y.shape[0] != 1 or y.shape[1] < 2:
        raise ValueError(f"one run on at least 2 scenarios is needed, got {y.shape}")
    e = y.shape[1]
    var = float(y[0].var(ddof=1))
    se, mean = math.sqrt(var / e), float(y.mean())
    half = float(scipy_stats.t.ppf(0.5 + level / 2, e - 1)) * se if se > 0 else 0.0
    return Interval(mean, mean - half, mean + half, se, float(e - 1),
                    Components(0.0, var, 0.0, 1, e))  # fmt: skip


@dataclass(frozen=True)
class Comparison:
    """A paired comparison of A against B on the same seeds and scenarios."""

    difference: Interval
    """mean(A) - mean(B) with its interval."""
    ratio: float
    """mean(A) / mean(B) - 1, the relative change (NaN where mean(B) is 0)."""
    ratio_low: float
    ratio_high: float
    p: float
    """The two-sided p-value of no difference (Satterthwaite t)."""


def compare(a: np.ndarray, b: np.ndarray, level: float = LEVEL) -> Comparison:
    """A against B, both [S, E] on the same seeds and scenarios (rows and columns paired).

    The relative change's interval is the delta method's on log(mean A / mean B), whose
    linearisation Y^A / mean A - Y^B / mean B is itself a crossed table.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"a paired comparison needs tables of one shape, got {a.shape}, {b.shape}")
    diff = interval(a - b, level)
    if diff.se > 0:
        p = float(2 * scipy_stats.t.sf(abs(diff.estimate) / diff.se, diff.df))
    else:
        p = 1.0 if diff.estimate == 0 else 0.0
    ma, mb = a.mean(), b.mean()
    ratio = lo = hi = math.nan
    if ma > 0 and mb > 0:
        log = interval(a / ma - b / mb, level)
        ratio = ma / mb - 1
        half = log.high - log.estimate
        lo, hi = ma / mb * math.exp(-half) - 1, ma / mb * math.exp(half) - 1
    elif ma == 0 and mb > 0:
        ratio = lo = hi = -1.0  # A never has it: a relative change of -100%, exactly
    return Comparison(diff, ratio, lo, hi, p)


Pairs = list[tuple[np.ndarray, np.ndarray]]
"""(A, B) tables of a ratio contrast: a cell and its control."""


def ratio_contrast(plus: Pairs, minus: Pairs, level: float = LEVEL) -> Comparison:
    r"""How a factor changes a ratio: exp(mean_+ log(A / B) - mean_- log(A / B)) - 1.

    ``plus`` and ``minus``: (A, B) pairs of [S, E] tables, every one on the same seeds and
    scenarios (a cell and its control, at the factor's level and at the other). Each
    log(mean A / mean B) is linearised as in :func:`compare`, Y^A / mean A - Y^B / mean B,
    so the contrast's linearisation is one crossed table; its interval on the log scale is
    mapped back. ``difference`` is the contrast of the log ratios with that interval; all
    NaN where a mean is not positive.
    """
    logs, lins = 0.0, 0.0
    for pairs, sign in ((plus, 1.0), (minus, -1.0)):
        for a, b in pairs:
            a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
            ma, mb = a.mean(), b.mean()
            if ma <= 0 or mb <= 0:
                nan = Interval(math.nan, math.nan, math.nan, math.nan, math.nan,
                               components(a - b)[0])  # fmt: skip
                return Comparison(nan, math.nan, math.nan, math.nan, math.nan)
            logs = logs + sign * math.log(ma / mb) / len(pairs)
            lins = lins + sign * (a / ma - b / mb) / len(pairs)
    lin = interval(lins, level)
    half = lin.high - lin.estimate
    if lin.se > 0:
        p = float(2 * scipy_stats.t.sf(abs(logs) / lin.se, lin.df))
    else:
        p = 1.0 if logs == 0 else 0.0
    diff = Interval(logs, logs - half, logs + half, lin.se, lin.df, lin.components)
    return Comparison(diff, math.exp(logs) - 1, math.exp(logs - half) - 1,
                      math.exp(logs + half) - 1, p)  # fmt: skip


def holm(p_values: list[float]) -> list[float]:
    """Holm's step-down adjustment of the p-values of one table's comparisons.

    p_(k) -> max_{j <= k} min(1, (m - j + 1) p_(j)) in ascending order: the family-wise
    error rate held at the level over the m comparisons.
    """
    m = len(p_values)
    order = np.argsort(p_values, kind="stable")
    adjusted, running = [0.0] * m, 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p_values[i]))
        adjusted[i] = running
    return adjusted


def seeds_needed(
    comp: Components,
    effect: float,
    *,
    scenarios: int | None = None,
    level: float = LEVEL,
    power: float = POWER,
    most: int = 1000,
) -> int | None:
    """The fewest seeds that detect ``effect`` at ``power``, on ``scenarios`` scenarios.

    ``comp``: the components of the difference's table. Power of the two-sided t test on
    S - 1 degrees of freedom (the seed term's, conservative), by its normal approximation:
    |effect| / SE(S, E) >= t_{S-1} + z_power. None where no seed count up to ``most``
    does: the scenarios' term alone is too wide (more scenarios are needed then).
    """
    e = comp.scenarios if scenarios is None else scenarios
    z = float(scipy_stats.norm.ppf(power))
    for s in range(2, most + 1):
        se = math.sqrt(comp.variance(s, e))
        t = float(scipy_stats.t.ppf(0.5 + level / 2, s - 1))
        if se == 0 or abs(effect) / se >= t + z:
            return s
    return None
