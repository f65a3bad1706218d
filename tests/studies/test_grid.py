import dataclasses

from cbfirl.cli import Parser
from cbfirl.stages import stages
from solvers.predictive_filter import PredictiveConfig
from solvers.qp_filter import FilterConfig
from studies.grid import add_study_arguments, build_grid, reported_results, study_from_args
from studies.methods import METHODS, filtered_methods, with_prerequisites
from studies.nodes import EvaluationSpec, FilteredSpec, TrainingSpec, report_node
from studies.profiles import StudyProfile

TINY = StudyProfile(train_profile="smoke", seeds=1, episodes=10, bootstrap=200)


def test_config_change_gets_a_new_cache_key():
    a = build_grid(TINY, ["racecar-8"], ["airl"], [1])
    b = build_grid(
        StudyProfile(train_profile="smoke", seeds=1, episodes=11), ["racecar-8"], ["airl"], [1]
    )
    keys = {n.kind: n.key for n in a}
    assert {n.kind: n.key for n in b}["airl"] != keys["airl"]  # evaluation changed
    assert {n.kind: n.key for n in b}["barrier"] == keys["barrier"]  # the barrier did not
    assert len({n.key for n in a}) == len(a)


def test_filter_settings_change_only_the_filtered_runs_keys():
    a = build_grid(TINY, ["racecar-8"], list(METHODS), [1])
    softer = StudyProfile(
        train_profile="smoke", seeds=1, episodes=10, filter=FilterConfig(slack_weight=10.0)
    )
    b = build_grid(softer, ["racecar-8"], list(METHODS), [1])
    # the runs behind the QP filter, and the run that trains with it in its loop
    filtered = {m: METHODS[m].filter for m in filtered_methods()}
    predictive = {m for m, name in filtered.items() if name == "predictive"}
    trained_with_it = {name for name, stage in stages().items() if stage.filter}
    reached = ({*filtered} | trained_with_it) - predictive
    for x, y in zip(a, b, strict=True):
        assert (x.key == y.key) == (x.kind not in reached), x.kind
    # the predictive filter's settings reach its runs alone
    c = build_grid(dataclasses.replace(TINY, predictive=PredictiveConfig(horizon=5)), ["racecar-8"],
                   list(METHODS), [1])  # fmt: skip
    for x, y in zip(a, c, strict=True):
        assert (x.key == y.key) == (x.kind not in predictive), x.kind


def test_study_flags_set_the_profile():
    parser = Parser(prog="study")
    add_study_arguments(parser)
    args = parser.parse_args(
        ["--profile", "smoke", "--filter.alpha", "10", "--episodes", "7", "--seeds", "2,5"]
    )
    profile, envs, seeds = study_from_args(args)
    assert profile.filter.alpha == 10.0 and profile.episodes == 7
    assert profile.train_profile == "smoke"  # the rest is the smoke profile's
    assert envs == ["racecar-8", "racecar-16", "drone-32"] and seeds == [2, 5]


def test_a_filtered_method_brings_the_run_it_filters():
    assert with_prerequisites(["cbfirl+qp"]) == ["airl", "cbfirl", "cbfirl+qp"]
    nodes = build_grid(TINY, ["racecar-8"], ["cbfirl+qp"], [1])
    kinds = {n.kind: n for n in nodes}
    assert set(kinds) == {"data", "barrier", "airl", "cbfirl", "cbfirl+qp"}
    assert {d.kind for d in kinds["cbfirl+qp"].deps} == {"cbfirl", "barrier"}
    assert kinds["cbfirl"] in kinds["cbfirl+qp"].deps



def test_reported_episodes_add_an_evaluation_of_each_run_and_evaluate_the_filters_on_them():
    plain = build_grid(TINY, ["racecar-8"], list(METHODS), [1])
    more = build_grid(dataclasses.replace(TINY, report_episodes=30), ["racecar-8"],
                      list(METHODS), [1])  # fmt: skip
    trained = [n for n in plain if isinstance(n.spec, TrainingSpec)]
    reports = [n for n in more if isinstance(n.spec, EvaluationSpec)]
    assert not any(isinstance(n.spec, EvaluationSpec) for n in plain)
    assert [r.deps for r in reports] == [(n,) for n in trained]  # each run, its key unchanged
    assert {r.spec.evaluation.episodes for r in reports} == {30}
    filtered = [n for n in more if isinstance(n.spec, FilteredSpec)]
    assert filtered and {n.spec.evaluation.episodes for n in filtered} == {30}
    assert {n.spec.evaluation.episodes for n in plain if isinstance(n.spec, FilteredSpec)} == {10}
    results = {n: {"of": n.key} for n in more}
    shown = reported_results(more, results, dataclasses.replace(TINY, report_episodes=30))
    for run, report in zip(trained, reports, strict=True):
        assert shown[run] == {"of": report.key}  # the tables read the run's report
    assert all(shown[n] == results[n] for n in filtered)
    assert report_node(trained[0], TINY) is trained[0]  # none asked: the run's own
