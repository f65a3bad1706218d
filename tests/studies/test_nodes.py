import hashlib
import json
from dataclasses import replace

import pytest

from cbfirl.envs import PAPER_ENVS
from cbfirl.train import PROFILES as TRAIN_PROFILES
from studies import ablation, fidelity, frontier
from studies.grid import build_grid
from studies.keys import GENERATOR_REVISIONS
from studies.methods import METHODS
from studies.nodes import (
    COST,
    ENV_COST,
    DataSpec,
    EvaluationSpec,
    FilteredSpec,
    TrainingSpec,
    airl_node,
    data_node,
    run_evaluation,
)
from studies.profiles import PROFILES, ROOT

COMMITTED_KEYS = {
    ("ablation", "paper"): (396, "df6e86700b71be8d"),
    ("ablation", "smoke"): (30, "19801af7471994c6"),
    ("fidelity", "paper"): (2590, "b5ac547046148a28"),
    ("fidelity", "smoke"): (225, "2ed62024563911f8"),
    ("frontier", "paper"): (1191, "1f4c48296e633183"),
    ("frontier", "smoke"): (213, "f8060ca9f2b80bc6"),
}
"""Each study's node count and the digest of its sorted node keys, as the cached and
committed results have them (measured at 2989d3f, before the node specs were typed; the
fidelity study's since its TRPO runs carry the generator's revision mark; the ablation's
and the frontier's since the predictive filter's config gained ``qp_backend``,
``start_iterations`` and ``warm_iterations`` and its default alpha became 2, so that
its runs get new keys; the fidelity study's again since its generator level became the
authors' whole generator and its loss level their look-ahead and script's w: 595 of its
1 000 nodes, the authors'-level cells, controls and their evaluations, moved, for its
rerun; its paper profile's 12 seeds then add seeds 6-12's nodes, and the authors'
generator's AIRL runs of their policy on their observation (with their data, barriers and
evaluations) the rest: 2 590; its paper-protocol evaluations' keys mark that their
results hold that protocol's count per episode; the ablation's and the frontier's paper
profiles since they report on 500 scenarios: each training run gains an evaluation node
on them and each filtered point is evaluated on them, under new keys, while every
training key stays, as :func:`test_the_studies_on_their_runs_own_scenarios_keep_their_keys`
shows)."""
ON_100 = {"ablation": (246, "9df4efc1f53ced08"), "frontier": (1041, "114d9140093f72dd")}
"""The paper profiles on their runs' own 100 scenarios, as the committed results had them
before they reported on 500 (the robots' still do)."""
MEASURED_KINDS = {
    "data", "barrier", "evaluation", "airl", "cbfirl-w0", "cbfirl", "qp-loop", "airl+qp",
    "cbfirl+qp", "airl+qp-loop", "airl+predictive",
}  # fmt: skip
"""The kinds of node the studies had when the digests were measured: a method added since
adds nodes of its own kind, and moves none of these."""
STUDIES = {"ablation": ablation, "fidelity": fidelity, "frontier": frontier}


def _digest(nodes) -> tuple[int, str]:
    keys = sorted(n.key for n in nodes if n.kind in MEASURED_KINDS)
    return len(keys), hashlib.sha256("\n".join(keys).encode()).hexdigest()[:16]


@pytest.mark.parametrize("study, profile", list(COMMITTED_KEYS))
def test_every_node_keeps_the_key_its_cached_result_has(study, profile):
    assert _digest(STUDIES[study].reachable(profile, PAPER_ENVS)) == COMMITTED_KEYS[study, profile]


@pytest.mark.parametrize("study", list(ON_100))
def test_the_studies_on_their_runs_own_scenarios_keep_their_keys(study, monkeypatch):
    profiles = STUDIES[study].PROFILES
    monkeypatch.setitem(profiles, "paper", replace(profiles["paper"], report_episodes=None))
    assert _digest(STUDIES[study].reachable("paper", PAPER_ENVS)) == ON_100[study]


def test_a_few_nodes_keep_their_folders():
    nodes = {(n.name, n.key) for n in ablation.reachable("paper")}
    for name, key in [
        ("barrier racecar-8", "cdea1b5bb0"),
        ("airl racecar-8 s1", "bcfe38218b"),
        ("airl+qp racecar-8 s1", "185f895119"),  # on 500 scenarios (e74ca0d9c1 on 100)
        ("airl+predictive drone-32 s1", "e435c3baf4"),  # (5d752d6f26 on 100)
        ("cbfirl drone-32 s3", "ce26f610d8"),
    ]:
        assert (name, key) in nodes


def test_each_node_is_a_typed_spec_whose_dependencies_it_names():
    nodes = ablation.reachable("smoke")
    specs = {type(n.spec) for n in nodes}
    assert {DataSpec, TrainingSpec, FilteredSpec} <= specs
    for n in nodes:
        if isinstance(n.spec, FilteredSpec):
            assert {d.kind for d in n.deps} == {n.spec.policy, "barrier"}
        if isinstance(n.spec, TrainingSpec) and n.spec.method == "cbfirl":
            assert n.kind == ("cbfirl-w0" if n.spec.cbfirl.weight == 0 else "cbfirl")
    evaluations = [n for n in fidelity.reachable("smoke") if isinstance(n.spec, EvaluationSpec)]
    assert evaluations and all(len(n.deps) == 1 for n in evaluations)
    assert {n.spec.protocol for n in evaluations} == {"ours", "paper"}


def test_a_nodes_cost_is_its_profiles_and_envs():
    def airl_on(name):
        profile = PROFILES[name]
        budgets = TRAIN_PROFILES[profile.train_profile]
        data = data_node(profile, "drone-32")
        return airl_node(run_evaluation(profile), budgets.airl, data, 1)

    assert airl_on("paper").cost == COST["paper"]["airl"] * ENV_COST["drone-32"]
    assert airl_on("smoke").cost == COST["smoke"]["airl"] * ENV_COST["drone-32"]
    # every kind the ablation's grid makes has a cost of its own, on every profile
    for name, prof in PROFILES.items():
        kinds = {n.kind for n in build_grid(prof, ["racecar-8"], list(METHODS), [1])}
        assert kinds <= set(COST[prof.train_profile]), name



def test_runs_trained_by_a_revised_generator_carry_its_mark_in_their_keys():
    profile = PROFILES["smoke"]
    budgets = TRAIN_PROFILES[profile.train_profile]
    airl = airl_node(run_evaluation(profile), budgets.airl, data_node(profile, "racecar-8"), 1)

    def mark(spec):
        return spec.content().get("generator_revision")

    def stage(generator):
        cbfirl = replace(budgets.cbfirl, generator=generator)
        return TrainingSpec(method="cbfirl", evaluation=airl.spec.evaluation, cbfirl=cbfirl)

    assert mark(airl.spec) is None and mark(stage("ppo")) is None  # PPO's keys stay
    assert mark(stage("trpo")) == GENERATOR_REVISIONS["trpo"]  # the stage's generator counts
    trpo_airl = replace(airl.spec, airl=replace(airl.spec.airl, generator="trpo"))
    assert mark(trpo_airl) == GENERATOR_REVISIONS["trpo"]  # and so does AIRL's own


ROBOT_ENVS, ROBOT_SEEDS = ["unicycle-8", "quadrotor-16"], [1, 2, 3, 4, 5]


@pytest.mark.parametrize("study", ["ablation", "frontier"])
def test_the_robots_committed_results_keep_their_keys(study):
    # results/robots/ was rendered from runs under these keys: a change to them orphans it
    meta = json.loads((ROOT / f"results/robots/{study}.json").read_text())
    config = meta["config"].get("study", meta["config"])  # the earliest runs': flat
    reported = config.get("report_episodes")  # on the scenarios it reported on
    profile = replace(STUDIES[study].PROFILES["paper"], report_episodes=reported)
    if study == "ablation":
        nodes = build_grid(profile, ROBOT_ENVS, list(METHODS), ROBOT_SEEDS)
    else:
        assert (meta["envs"], meta["seeds"]) == (ROBOT_ENVS, ROBOT_SEEDS)
        nodes = frontier.build_nodes(profile, ROBOT_ENVS, ROBOT_SEEDS)[0]
    committed = sorted((r["kind"], r["env"], r["seed"], r["key"]) for r in meta["runs"])
    kinds = {r["kind"] for r in meta["runs"]}  # a method added since has nodes of its own
    assert sorted((n.kind, n.env, n.seed, n.key) for n in nodes if n.kind in kinds) == committed
