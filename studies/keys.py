"""What a study node's cache key hashes of a config, with the history that keeps keys valid.

A config field added after runs were cached would change every key it enters, and
every finished run would count as unfinished. :data:`NEUTRAL` records, per config type,
the value each such field had implicitly before it existed; :func:`key_content` leaves a
field out while it holds that value, so the old runs keep their keys and any other
value, a changed default included, gets a key of its own. A field added to a config that
study keys hash gets its entry here, at the behaviour the cached runs were computed with.
A change of code that moves some runs' numbers with no field to show it gets a mark in
:data:`GENERATOR_REVISIONS` (or :data:`CERTIFY_REVISION`), so those runs get new keys and
a warm cache recomputes them.
"""

from __future__ import annotations

import dataclasses

from cbfirl.airl import AIRLConfig
from cbfirl.barrier import BarrierConfig, CertifyConfig
from cbfirl.cbf_loss import CBFIRLConfig
from solvers.obstacles import ORACLE_FIELDS
from solvers.predictive_filter import PredictiveConfig
from solvers.qp_filter import FilterConfig

TRPO_BEFORE = {
    "max_kl": 0.01, "cg_iterations": 10, "cg_damping": 1e-5, "backtrack_ratio": 0.8,
    "max_backtracks": 15,
}  # fmt: skip
"""The TRPO settings of AIRL runs from before the TRPO generator (they never used them)."""
NEUTRAL: dict[type, dict[str, object]] = {
    AIRLConfig: {
        "generator": "ppo", "trpo": TRPO_BEFORE, "trpo_steps": 1, "scenarios": "fresh",
        "advantages": "global", "line_search": "fixed", "policy": "squashed",
        "trpo_ratio": "sampling", "generator_reward": "f", "replay_paths": None,
        "baseline": "network", "train_horizon": None, "normalise": True,
    },
    BarrierConfig: {
        "variant": "relative", "dangerous_set": "ours", "observation_radius": 1.0,
        "epsilon": 1e-12, "top_k": 0, "loss": "ours", "weight_decay": 0.0, "draws": "random",
    },
    CBFIRLConfig: {
        "loss": "eq4", "lookahead": 2, "lookahead_obstacles": "drift", "pad_last": False,
        "gain": 0.5, "authors_unsafe_weight": 2.0,
        "authors_unsafe_margin": 1e-3, "states": 0, "replacement": False, "generator": None,
        "trpo_steps": None, "bc_coef": None, "scenarios": None, "entropy_coef": None,
        "advantages": None, "line_search": None, "policy": None, "trpo_ratio": None,
        "generator_reward": None, "gae_lambda": None, "disc_lr": None, "disc_batch": None,
        "disc_noise": None, "replay_paths": None, "max_kl": None, "baseline": None,
        "steps_per_iteration": None, "train_horizon": None,
    },
    CertifyConfig: {"known": False},
    FilterConfig: ORACLE_FIELDS,
    PredictiveConfig: ORACLE_FIELDS,
}  # fmt: skip
"""Per config type, each field added after cached runs and the value they were run with."""


GENERATOR_REVISIONS: dict[str, str] = {"trpo": "closed-form-fisher"}
"""Per policy generator, the mark of the last change of its code that moved its runs'
numbers: TRPO's Fisher-vector products in closed form rather than by double backward
(the same matrix, other rounding), and one forward pass per line-search trial. A
training run whose policy updates use the generator carries the mark in its key."""


CERTIFY_REVISION = "doomed-to-r1"
"""The mark of the last change of the verifier (:mod:`solvers.certify`) or of the
counterexample-guided retraining (:mod:`cbfirl.barrier.certified`) that moved what the
retraining finds: boxes split where h's bounds spread most, h's mean-value bounds, R3's
alpha h >= alpha max(h_lo, 0) where h >= 0, and R3's counterexamples that collide
whatever the input trained to h < 0. A retrained barrier carries it in its key."""


def key_content(config: object) -> dict:
    """What a cache key hashes of a config dataclass: ``asdict``, less neutral fields.

    A field of :data:`NEUTRAL` is left out while it holds its value there; a nested
    config counts by its own key content.
    """
    neutral = NEUTRAL.get(type(config), {})
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        content = key_content(value) if dataclasses.is_dataclass(value) else value
        if f.name in neutral and content == neutral[f.name]:
            continue
        out[f.name] = content
    return out
