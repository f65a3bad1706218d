"""The learning side: robots, envs, the expert and its data, the barrier, AIRL and CBFIRL.

The names below are its public API, each imported from its module when first asked for
(so that ``python -m cbfirl.data`` imports no training code)::

    from cbfirl import make_env, Barrier, load_barrier, policy_factory, evaluate_episodes
"""

from solvers import lazy_exports

_PUBLIC = {
    "ControlAffineRobot": "cbfirl.systems", "LinearRobot": "cbfirl.systems",
    "FullSystem": "cbfirl.systems", "register_robot": "cbfirl.systems",
    "EnvSetting": "cbfirl.envs", "ENV_NAMES": "cbfirl.envs", "BatchedEnv": "cbfirl.envs",
    "make_env": "cbfirl.envs", "register_setting": "cbfirl.envs",
    "Policy": "cbfirl.rollout", "Metrics": "cbfirl.rollout",
    "evaluate_episodes": "cbfirl.rollout",
    "Expert": "cbfirl.expert", "DataConfig": "cbfirl.data", "load_or_generate": "cbfirl.data",
    "PairBarrier": "cbfirl.barrier", "Barrier": "cbfirl.barrier",
    "BarrierConfig": "cbfirl.barrier", "load_barrier": "cbfirl.barrier",
    "save_barrier": "cbfirl.barrier",
    "AIRLConfig": "cbfirl.airl", "CBFIRLConfig": "cbfirl.cbf_loss",
    "load_policy": "cbfirl.checkpoints", "policy_factory": "cbfirl.policies",
    "Run": "cbfirl.train", "TrainingStage": "cbfirl.stages", "StageHooks": "cbfirl.stages",
    "register_stage": "cbfirl.stages",
}  # fmt: skip
# not here: cbfirl.train.train and cbfirl.rollout.rollout, which share their module's name
__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = lazy_exports(__name__, _PUBLIC)
