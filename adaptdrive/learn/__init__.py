"""Learning: CNN policy/value, n-step TD (eq. 6), inner loop (eq. 5-8), outer loop (eq. 9), baselines.

Vocabulary: an *inner step* adapts (theta, phi) to one task from one segment; a *meta-iteration*
updates the initialisation from a meta-batch of tasks; an *update* at test time is one inner-rule
step on the latest ``AdaptConfig.steps_per_update`` env steps of a continuing stream.
"""

from adaptdrive.learn.adapt import AdaptResult, adapt_on_task, few_shot_returns
from adaptdrive.learn.baselines import PretrainLearner, PretrainStats, random_init
from adaptdrive.learn.inner import InnerResult, IterationStats, SegmentTensors, inner_step, segment_tensors
from adaptdrive.learn.meta import MetaLearner, MetaStats, meta_gradient
from adaptdrive.learn.policy import Networks, build_networks, make_act_fn, policy_dist, values
from adaptdrive.learn.td import bootstrap_from_values, n_step_td

__all__ = [
    "AdaptResult", "InnerResult", "IterationStats", "MetaLearner", "MetaStats", "Networks", "PretrainLearner",
    "PretrainStats", "SegmentTensors", "adapt_on_task", "bootstrap_from_values", "build_networks",
    "few_shot_returns", "inner_step", "make_act_fn", "meta_gradient", "n_step_td", "policy_dist",
    "random_init", "segment_tensors", "values",
]
