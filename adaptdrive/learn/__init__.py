"""Learning: policy/value networks, n-step TD (eq. 6), inner loop (eq. 5-8), outer loop (eq. 9), baselines.

Vocabulary: an *inner step* adapts (theta, phi) to one task from one segment; a *meta-iteration*
updates the initialisation from a meta-batch of tasks; an *update* at test time is one update of the
stream's rule (``rules``: the NN controller of eq. 5-8, or PPO fine-tuning) on the latest
``AdaptConfig.steps_per_update`` env steps of a continuing stream.

What a user calls (the rest lives in the submodules: ``td``, ``inner``, ``meta``, ``rules``, ``common``)::

    nets = build_networks(env_cfg.obs_shape, ModelConfig())
    meta = MetaLearner(nets, InnerConfig(), MetaConfig())       # eq. 9 over eq. 5-8
    for it in range(50):
        meta.iteration(sampler, taskset.seen[:4], seed=it)
    theta, phi = meta.params()
    result = adapt_on_task(nets, theta, phi, sampler, taskset.unseen[0], InnerConfig(), AdaptConfig(), seed=0)
    rows = evaluate_policy(nets, [result.theta], sampler, [taskset.unseen[0]], seed=1)
"""

from adaptdrive.config import AdaptConfig, InnerConfig, MetaConfig, ModelConfig, PretrainConfig
from adaptdrive.learn.adapt import AdaptResult, adapt_on_task, adapt_streams, few_shot_returns
from adaptdrive.learn.baselines import PretrainLearner, random_init
from adaptdrive.learn.evaluate import evaluate_adapted, evaluate_policy, summarise
from adaptdrive.learn.meta import MetaLearner
from adaptdrive.learn.policy import Networks, build_networks, make_act_fn
from adaptdrive.learn.rules import UpdateRule, make_rule

__all__ = [
    "AdaptConfig", "AdaptResult", "InnerConfig", "MetaConfig", "MetaLearner", "ModelConfig", "Networks",
    "PretrainConfig", "PretrainLearner", "adapt_on_task", "adapt_streams", "build_networks", "evaluate_adapted",
    "evaluate_policy", "few_shot_returns", "make_act_fn", "make_rule", "random_init", "summarise", "UpdateRule",
]
