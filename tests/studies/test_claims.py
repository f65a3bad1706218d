"""A claim's verdict: its interval on the claimed side, after Holm over its table."""

import numpy as np
import pandas as pd
import pytest

from studies import claims
from studies.claims import Claim
from studies.episodes import episode_frame


def test_a_claim_is_read_with_its_interval_side_and_the_holm_correction():
    rng = np.random.default_rng(0)
    base = rng.normal(1.0, 0.3, (5, 100))
    noise = rng.normal(0, 0.3, (5, 100))  # centred on every seed and scenario: a mean of 0
    noise = noise - noise.mean(1, keepdims=True) - noise.mean(0, keepdims=True) + noise.mean()
    tables = {"a": base - 0.5, "b": base, "c": base - 0.01 + noise}
    episodes = pd.concat([
        pd.DataFrame({"env": "e", "method": m, "seed": s, "scenario": range(100),
                      "contacts": table[s]})
        for m, table in tables.items() for s in range(5)
    ])  # fmt: skip
    found = claims.evaluate([
        claims.Claim("less", "a below b", "e", "a", "b", "contacts", "less"),
        claims.Claim("greater", "a above b", "e", "a", "b", "contacts", "greater"),
        claims.Claim("tiny", "c below b", "e", "c", "b", "contacts", "less"),
        claims.Claim("not-half", "a is not b less half", "e", "a", "b", "contacts", "excludes",
                     -0.5),
        claims.Claim("not-zero", "a is not b", "e", "a", "b", "contacts", "excludes", 0.0),
    ], episodes).set_index("id")  # fmt: skip
    assert found.loc["less", "verdict"] == claims.ESTABLISHED
    assert found.loc["greater", "verdict"] == claims.NOT_ESTABLISHED  # the other side
    assert pd.isna(found.loc["greater", "seeds_needed"])  # no seed count establishes it
    assert found.loc["tiny", "verdict"] == claims.NOT_ESTABLISHED
    assert found.loc["tiny", "seeds_needed"] > 5  # more seeds would tell
    assert found.loc["not-half", "verdict"] == claims.NOT_ESTABLISHED  # -0.5 is inside
    assert found.loc["not-zero", "verdict"] == claims.ESTABLISHED
    assert (found.p_holm >= found.p).all()


def test_the_markdown_gives_each_claims_interval_verdict_and_what_would_detect_it():
    rng = np.random.default_rng(0)
    b = rng.poisson(1.0, size=(5, 200)).astype(float)
    cells = [({"env": "e", "method": m, "seed": s + 1, "eval_seed": 0},
              {"success": [1] * 200, "collided": [0] * 200, "contacts": list(y[s])})
             for m, y in (("a", np.maximum(b - 1, 0)), ("b", b), ("same", b)) for s in range(5)]
    table = episode_frame(cells)
    found = claims.evaluate([Claim("x.fewer", "a collides less", "e", "a", "b", "contacts", "less"),
                             Claim("x.same", "same collides less", "e", "same", "b", "contacts",
                                   "less"),
                             Claim("x.more", "b collides less", "e", "b", "a", "contacts",
                                   "less")], table)  # fmt: skip
    text = claims.markdown(found)
    assert "| `x.fewer`: a collides less | e | " in text and "| established |" in text
    assert "not established (no difference seen)" in text
    assert "not established (the difference seen is the other way)" in text


def test_a_contrast_claims_how_a_factor_changes_its_cells_ratio_to_their_controls():
    rng = np.random.default_rng(1)
    base = rng.poisson(2.0, size=(5, 200)).astype(float)
    tables = {"halved": rng.binomial(base.astype(int), 0.5), "control-1": base,
              "kept": rng.binomial(base.astype(int), 0.9), "control-2": base}  # fmt: skip
    cells = [({"env": "e", "method": m, "seed": s + 1, "eval_seed": 0},
              {"success": [1] * 200, "collided": [0] * 200, "contacts": list(y[s])})
             for m, y in tables.items() for s in range(5)]  # fmt: skip
    contrast = claims.Contrast("f.main", "the factor halves the ratio", "e",
                               (("halved", "control-1"),), (("kept", "control-2"),), "contacts")
    (row,) = claims.evaluate_available([contrast], episode_frame(cells)).itertuples()
    assert row.change == pytest.approx(0.5 / 0.9 - 1, abs=0.05)
    assert row.change_low < row.change < row.change_high < 0
    assert row.verdict == claims.ESTABLISHED and row.a == "halved" and row.b == "kept"
    missing = claims.Contrast("f.none", "", "e", (("halved", "absent"),), (("kept", "control-2"),),
                              "contacts")  # fmt: skip
    assert claims.evaluate_available([missing], episode_frame(cells)).empty
