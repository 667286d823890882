"""Generalization benchmark (issue 22): train on the ``drawn`` suite's seen family, evaluate on held-out maps.

Every method trains on the seen family (200 conditions drawing their maps from 1,000 seeds,
``adaptdrive/suites/drawn.yaml``) with the same env, reward and episode ends as the learning
benchmark (``configs/learning.yaml``), and every ``--eval-every`` env steps drives the mean action
on **100 episodes per group** (``--episodes``): ``heldout`` (seen-range conditions on 1,000 maps
outside the seen pool), ``unseen`` (conditions outside the seen ranges, on held-out maps) and
``seen`` (the seen conditions on seen maps). The episodes of a group are the same for every
method, seed and evaluation point (:func:`adaptdrive.experiment.group_scenarios`: distinct maps),
and the success rate comes with its 95 % Wilson interval; lane discipline (fraction of steps in the
opposite lane, on the centre line, on the sidewalk; clean success) is in every row.

Methods (each one run directory under ``--root``, resumed where it stopped):

* ``pre``, ``pre-s1``: Pre-RL on the state observation, the learning regime (``configs/learning.yaml``)
  on the family, seeds 0 and 1;
* ``meta``: Meta-RL (the learning benchmark's ``meta`` overrides), evaluated after its inner step on
  each evaluation scenario (MAML's post-adaptation test); ``meta-hist4-g999-500k``: Meta-RL at parity
  (``meta-parity-a001``, ``zoo:meta-urban``'s regime) with the history at gamma 0.999, 500k env steps;
* ``sb3-ppo``, ``sb3-sac``: Stable-Baselines3 PPO (the learning benchmark's) and SAC (MLP 256x256,
  replay buffer 200k, batch 256, one gradient step per vector step of 2 envs) on
  :func:`adaptdrive.make_gym_env` (the same env, reward and tasks); ``sb3-ppo-hist4``,
  ``sb3-sac-hist4``: the same on ``pre-hist4``'s observation (``env.state_history=4``);
  ``sb3-ppo-hist4-g999-500k``: SB3 PPO with the history at gamma 0.999, 500k env steps (the regime's settings);
* ``pre-cnn``: Pre-RL with the CNN on the 64 px top-down view (the learning benchmark's ``pre-cnn``);
  ``pre-cnn-regime-300k``: the same view on the chosen regime's reward and discount (lane charge 2.0, ends at 50,
  gamma 0.999), 300k env steps;
* ``pre-lane``, ``pre-lane2``: ``pre`` with the per-step lane charge (``env.reward.opposite_step`` and
  ``sidewalk_step`` 0.2 or 2.0, envs/reward.py), to see what it does to learning and to lane discipline
  (``pre-lane2-500k``: the same at 500k env steps, a screening run);
* ``pre-hist4``: ``pre`` with ``env.state_history=4`` (the ego entries of the 4 previous steps appended to
  the state: the car's response to its actions, from which grip, mass and steering show), 3M env steps, the
  held-out target's budget (``pre-hist4-500k``, ``pre-hist4-500k-s1``: the same at 500k env steps, seeds 0
  and 1, screening runs; ``pre-hist1-500k``: one previous step only, the ablation; ``pre-500k``: their control,
  no history on the same 500k schedule; ``pre-g999-500k``: ``pre-500k`` at gamma 0.999, also evaluated on the
  validation family; ``pre-hist4-g999-500k``, ``-s1``: both changes; ``pre-hist4-g999``: both at 3M;
  ``pre-hist4-g999-lane2-500k``: both with the lane charge at 2.0 (``pre-hist4-g999-lane2``: at 3M); ``pre-hist4-g999-ends50-500k``: both with
  the terminal terms at 50 instead of 10 / 5 / 5; ``pre-hist4-g999-lane2-ends50-500k``, ``-s1``: with both; ``pre-hist4-g999-lane2-ends50``: at 3M);
* the training draw of that regime at 500k: ``-seg2k-500k`` (2 conditions x 2,048 steps per iteration instead of
  8 x 512: fewer episodes cut by a condition switch) and ``-plr-500k`` (half the segments replay failed seen
  scenarios: ``pretrain.replay_fraction``, prioritized level replay); ``-stack1-500k``: the whole previous state
  beside the current one (``env.state_stack=1``: how the traffic in the lidar moves);
* ``pre-pool8``, ``pre-pool100`` (``pre-pool8-s1``: seed 1): the map-pool size sweep, Pre-RL in the chosen regime with the seen pool cut to
  8 or 100 maps (same conditions, same held-out groups), at ``--sweep-budget`` (500k); its 1,000-map point is
  ``pre-hist4-g999-lane2-ends50-500k`` (the same regime and schedule on the whole pool, :data:`SWEEP_FULL`).

**Map cache:** every run keeps up to 500 generated maps per worker (``env.map_cache``, about 3 MB each,
1.5 GB per worker), half the seen pool, so the map-cache hit rate of training climbs towards one half
(at the default 16 maps a 1,000-map pool hits 2 % of its resets and Pre-RL runs at 0.79x the
fixed-task loop; at a 0.41 hit rate 0.85x: ``benchmarks/iteration.py --pool``). The evaluation
episodes run on the training workers and push training maps out of the cache; the runs log the hit
rate as ``env-stats`` rows.

**Evaluation cost, bounded:** a group's 100 episodes run in rounds of as many as the sampler has
workers, each round only until its episodes end (:func:`adaptdrive.learn.evaluate.evaluate_episodes`),
so a point costs about 3 x 100 x 1.2 x the mean episode length (~140k env steps at ~380 steps) of
mean-action driving, never more than 3 x 100 x the 1,600-step horizon cap; the points are
``--eval-every`` apart (default: every 100k env steps, at most ``MAX_POINTS`` points per run, so a
3M-step run evaluates every 200k). Each point's ``eval_s`` is in the run's metrics.

    python benchmarks/generalization.py --methods pre               # one method (its default budget)
    python benchmarks/generalization.py --methods pre-pool8 pre-pool100 --eval-every 1000000   # the sweep
    python benchmarks/generalization.py --report-only               # JSON + figure from the runs so far
    python benchmarks/generalization.py --report-only --root benchmarks/runs/generalization  # the committed runs
    python benchmarks/generalization.py --quick                     # every part at toy scale

Writes ``benchmarks/results/generalization.json`` and ``generalization.png`` (``_quick`` for --quick).
Each run's point chosen on validation (``selected``: :func:`selected_point`) is listed beside its last.
A method whose run is not under ``--root`` keeps its curves from the JSON (``from_previous``).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS, provenance, write_result  # noqa: E402
from learning import (  # noqa: E402
    OVERRIDES,
    ROOT,
    _wall,
    finish_success_figure,
    ppo_model,
    run_adaptdrive,
    run_sb3,
    train_all,
)

#: The groups evaluated at every point, in table order.
GROUPS = ("heldout", "unseen", "seen")
#: At most this many evaluation points per run (--eval-every grows for long budgets).
MAX_POINTS = 15
#: What every adaptdrive method adds to its learning-benchmark overrides (besides the family's suite and evaluation):
#: the workers act themselves (Pre-RL's loop at 0.92x raw instead of 0.65x, benchmarks/results/iteration_metadrive_state.json).
FAMILY = ["run.eval_tasks=1", "run.checkpoint_every=5", "sampler.inference=worker"]
#: In a finished method's run directory: the date and the benchmark command that finished it (the JSON's
#: ``measured_by``, so a --report-only rebuild keeps saying which command measured each method).
MEASURED_BY = "measured_by.json"
#: the per-step lane charge at 2.0 (env settings only, so an SB3 peer's env takes them too)
LANE_STEP2 = ["env.reward.opposite_step=2.0", "env.reward.sidewalk_step=2.0"]
#: ``pre`` with the per-step lane charge at 2.0 (``pre-lane2``, ``pre-lane2-500k``).
LANE2 = [*OVERRIDES["pre"], *LANE_STEP2]
#: the regime the 500k screens chose: the ego history of 4 steps at gamma 0.999
HIST4_G999 = ["env.state_history=4", "inner.gamma=0.999"]
#: the ends priced at 50: success bonus, collision and off-road penalties (MetaDrive's 10 / 5 / 5)
ENDS50 = ["env.reward.success=50.0", "env.reward.collision=50.0", "env.reward.off_road=50.0"]
#: the chosen regime's env settings alone (the history, the lane charge, the ends at 50): what an SB3 peer's env takes
REGIME_ENV = ["env.state_history=4", *LANE_STEP2, *ENDS50]
#: the step limit as part of the task: its fraction left in the state, and a terminal (not a truncation) at it
TIME_LIMIT = ["env.time_feature=true", "env.time_limit=terminal"]
#: two seen conditions per iteration on 2,048-step segments (in place of 8 on 512): fewer episodes cut by a condition switch
SEG2K = ["pretrain.tasks_per_iteration=2", "pretrain.segment_steps=2048"]
#: Per method: how it trains, its overrides (adaptdrive) or model (SB3), and its default budget.
METHODS: dict[str, dict[str, Any]] = {
    "pre": {"overrides": OVERRIDES["pre"], "budget": 3_000_000},
    "pre-s1": {"overrides": [*OVERRIDES["pre"], "seed=1"], "budget": 3_000_000},
    "meta": {"overrides": OVERRIDES["meta"], "budget": 2_000_000},
    "sb3-ppo": {"algorithm": "ppo", "budget": 2_000_000},
    "sb3-sac": {"algorithm": "sac", "budget": 1_000_000},
    "pre-cnn": {"overrides": OVERRIDES["pre-cnn"], "budget": 300_000},
    "pre-lane": {"overrides": [*OVERRIDES["pre"], "env.reward.opposite_step=0.2", "env.reward.sidewalk_step=0.2"],
                 "budget": 3_000_000},
    # at 0.2 a step on the centre line (overlap 0.5) cost 0.1 against ~0.8 of progress per step and the
    # car drove on the line more, not less (docs/results.md); at 2.0 it costs more than the progress it buys
    "pre-lane2": {"overrides": LANE2, "budget": 3_000_000},
    # the same for 500k env steps: the screening run that showed the charge at 2.0 worth a long one
    "pre-lane2-500k": {"overrides": LANE2, "budget": 500_000},
    # the state with the ego entries of the 4 previous steps (env.state_history, envs/base.py: StateHistory): can
    # the policy tell grip, mass and steering from the car's response and so hold on the unseen dynamics?
    "pre-hist4": {"overrides": [*OVERRIDES["pre"], "env.state_history=4"], "budget": 3_000_000},
    # the same for 500k env steps: a screening run, against pre and pre-s1 at their 500k points
    "pre-hist4-500k": {"overrides": [*OVERRIDES["pre"], "env.state_history=4"], "budget": 500_000},
    "pre-hist4-500k-s1": {"overrides": [*OVERRIDES["pre"], "env.state_history=4", "seed=1"], "budget": 500_000},
    # the control of the 500k screens: no history, its step sizes decayed to 0 at 500k as theirs were (pre's and
    # pre-s1's 500k points are at 2/3 of the peak step size, mid-way through a 1.5M schedule, not a like-for-like)
    "pre-500k": {"overrides": OVERRIDES["pre"], "budget": 500_000},
    # the discount: at gamma 0.995 the discounted return from an episode's start prefers zoo:pre-drawn's own fast
    # driver to one 9 km/h slower on every validation condition, while the episode reward and success prefer the
    # slower one (benchmarks/results/adapt_headroom_reward.json): does gamma 0.999 (a 1,000-step horizon, longer
    # than a route) learn a driver that stays on the road? Against pre-500k, the same schedule; also evaluated on
    # the validation family, the group a regime should be chosen on
    "pre-g999-500k": {"overrides": [*OVERRIDES["pre"], "inner.gamma=0.999"], "budget": 500_000,
                      "groups": ["validation"]},
    # both: the ego history at gamma 0.999, against pre-hist4-500k (chosen on validation)
    "pre-hist4-g999-500k": {"overrides": [*OVERRIDES["pre"], *HIST4_G999],
                            "budget": 500_000, "groups": ["validation"]},
    "pre-hist4-g999-500k-s1": {"overrides": [*OVERRIDES["pre"], *HIST4_G999, "seed=1"],
                               "budget": 500_000, "groups": ["validation"]},
    # the regime both screens chose (seeds 0 and 1), at the held-out target's budget: its step sizes decay to 0
    # at 3M, so its 500k point is mid-schedule and not the 500k screens' like-for-like
    "pre-hist4-g999": {"overrides": [*OVERRIDES["pre"], *HIST4_G999],
                       "budget": 3_000_000, "groups": ["validation"]},
    # the regime with the lane charge at 2.0, which its 500k screen chose on validation (success 0.81 both,
    # clean success 0.78 against 0.29), at the held-out target's budget
    "pre-hist4-g999-lane2": {"overrides": [*LANE2, *HIST4_G999],
                             "budget": 3_000_000, "groups": ["validation"]},
    # the per-step lane charge at 2.0 on that regime, a 500k screen against pre-hist4-g999-500k (clean success)
    "pre-hist4-g999-lane2-500k": {"overrides": [*LANE2, *HIST4_G999],
                                  "budget": 500_000, "groups": ["validation"]},
    # the ends priced higher: at MetaDrive's terminal terms (success +10, collision and off road -5) an episode
    # that crashes at 80 % of its route keeps ~4/5 of the reward of one that arrives, so the return barely tells
    # them apart; here each end is worth 50 (a quarter of a route's progress), a 500k screen against
    # pre-hist4-g999-500k (chosen on validation; the metric, success, is unchanged)
    "pre-hist4-g999-ends50-500k": {"overrides": [*OVERRIDES["pre"], *HIST4_G999, *ENDS50], "budget": 500_000,
                                   "groups": ["validation"]},
    # both reward changes: the lane charge and the ends at 50 (each tied the regime's validation success alone)
    "pre-hist4-g999-lane2-ends50-500k": {"overrides": [*LANE2, *HIST4_G999, *ENDS50], "budget": 500_000,
                                         "groups": ["validation"]},
    # its second seed, and the regime it makes (chosen on validation, 0.90 against 0.81 for each change alone)
    # at the held-out target's budget
    "pre-hist4-g999-lane2-ends50-500k-s1": {"overrides": [*LANE2, *HIST4_G999, *ENDS50, "seed=1"], "budget": 500_000,
                                            "groups": ["validation"]},
    "pre-hist4-g999-lane2-ends50": {"overrides": [*LANE2, *HIST4_G999, *ENDS50], "budget": 3_000_000,
                                    "groups": ["validation"]},
    # the step limit in the task (env.time_feature + env.time_limit terminal, docs/architecture.md): the chosen
    # regime's 3M run slowed below the limit's 18 km/h after 2M (held-out 0.79 at 2M, 0.35 at 3M, half of the
    # episodes out of time) because a truncated episode costs nothing; does a limit the driver sees and pays for
    # keep it at the target's pace to 3M?
    "pre-hist4-g999-lane2-ends50-time": {"overrides": [*LANE2, *HIST4_G999, *ENDS50, *TIME_LIMIT],
                                         "budget": 3_000_000, "groups": ["validation"]},
    # its second seed (the target asks for two), and its 500k screen against pre-hist4-g999-lane2-ends50-500k (the
    # same schedule, decayed to 0 at 500k): does the limit cost anything early, where the drift had not begun?
    "pre-hist4-g999-lane2-ends50-time-s1": {"overrides": [*LANE2, *HIST4_G999, *ENDS50, *TIME_LIMIT, "seed=1"],
                                            "budget": 3_000_000, "groups": ["validation"]},
    "pre-hist4-g999-lane2-ends50-time-500k": {"overrides": [*LANE2, *HIST4_G999, *ENDS50, *TIME_LIMIT],
                                              "budget": 500_000, "groups": ["validation"]},
    # the limit's schedule stretched to 5M (seed 0, the default seed): both 3M runs were still rising at their ends
    # (held-out 0.86 / 0.87, validation 0.84 / 0.90), so is the held-out target a matter of budget? Its step sizes
    # decay to 0 at 5M, so its 3M point is at 2/5 of the peak, not the 3M runs' annealed end
    "pre-hist4-g999-lane2-ends50-time-5m": {"overrides": [*LANE2, *HIST4_G999, *ENDS50, *TIME_LIMIT],
                                            "budget": 5_000_000, "groups": ["validation"]},
    # its second seed: seed 0 ended at held-out 0.88 [0.80, 0.93], one seed short of the target's two; does a
    # second seed's 5M end reach 0.9, or is 0.86-0.88 where this regime ends?
    "pre-hist4-g999-lane2-ends50-time-5m-s1": {"overrides": [*LANE2, *HIST4_G999, *ENDS50, *TIME_LIMIT, "seed=1"],
                                               "budget": 5_000_000, "groups": ["validation"]},
    # the regime without the limit at 1M, its step sizes decayed to 0 there: the 500k screens (decayed at 500k) ended
    # at 0.86 / 0.83 held-out while the 3M run's points at 500k-2M (mid-schedule) stayed at 0.58-0.79; is it the
    # annealed end of a schedule that drives best, and does a schedule twice as long end better (before the drift
    # the 3M run showed after 2M)? Two seeds, evaluated at 500k (mid-schedule) and 1M
    "pre-hist4-g999-lane2-ends50-1m": {"overrides": [*LANE2, *HIST4_G999, *ENDS50], "budget": 1_000_000,
                                       "groups": ["validation"]},
    "pre-hist4-g999-lane2-ends50-1m-s1": {"overrides": [*LANE2, *HIST4_G999, *ENDS50, "seed=1"], "budget": 1_000_000,
                                          "groups": ["validation"]},
    # the segment: with 200 seen conditions and 8 drawn per iteration a worker's env changes condition at every
    # 512-step segment, and a changed condition resets the env, so every episode longer than what is left of its
    # segment is cut unfinished: in the last 200k steps of pre-hist4-g999-lane2-ends50-1m only 42 % of the training
    # steps lay in episodes that ended (26 of them arrived). Two conditions per iteration on 2,048-step segments
    # (the same 4,096 steps and minibatches per update) cut one episode per segment, not each
    "pre-hist4-g999-lane2-ends50-seg2k-500k": {"overrides": [*LANE2, *HIST4_G999, *ENDS50, *SEG2K], "budget": 500_000,
                                               "groups": ["validation"]},
    # prioritized level replay (adaptdrive/learn/replay.py): both seeds of the 3M runs failed the same held-out maps
    # at the same points, so half of each iteration's segments replay a seen (condition, map) it failed, by PLR's
    # rank and staleness probabilities (beta 0.3, rho 0.3); against pre-hist4-g999-lane2-ends50-500k (the same seed)
    "pre-hist4-g999-lane2-ends50-plr-500k": {"overrides": [*LANE2, *HIST4_G999, *ENDS50, "pretrain.replay_fraction=0.5"],
                                             "budget": 500_000, "groups": ["validation"]},
    # the state's previous step whole (env.state_stack=1: lidar and navigation of t-1 beside t): collisions are most of
    # the regime's held-out failures (0.11 of 0.14 at 500k), and one lidar scan shows where the other vehicles are,
    # not where they are going; against pre-hist4-g999-lane2-ends50-500k (the same seed)
    "pre-hist4-g999-lane2-ends50-stack1-500k": {"overrides": [*LANE2, *HIST4_G999, *ENDS50, "env.state_stack=1"],
                                                "budget": 500_000, "groups": ["validation"]},
    # Meta-RL at parity (zoo:meta-urban's regime, learning.py's meta-parity-a001) on the chosen regime's
    # observation and discount, against pre-hist4-g999-500k at equal env steps (issue 23's base-skill parity)
    "meta-hist4-g999-500k": {"overrides": [*OVERRIDES["meta-parity-a001"], *HIST4_G999], "budget": 500_000,
                             "groups": ["validation"]},
    # the ablation: one previous step only (the car's last response: speed change and yaw rate); does K=1 carry
    # the gain of K=4, i.e. is it the accelerations, or does telling grip and mass apart need the longer window?
    "pre-hist1-500k": {"overrides": [*OVERRIDES["pre"], "env.state_history=1"], "budget": 500_000},
    # the peers on the same observation (a peer gets the same env): SB3 PPO and SAC with the history
    "sb3-ppo-hist4": {"algorithm": "ppo", "sets": ["env.state_history=4"], "budget": 2_000_000},
    "sb3-sac-hist4": {"algorithm": "sac", "sets": ["env.state_history=4"], "budget": 1_000_000},
    # the peer at equal env steps against the 500k screens of the chosen regime, with both settings that regime's
    # tuning found (the history and gamma 0.999; SB3's own hyperparameters otherwise): what was tuned for
    # Pre-RL (the discount, two values; the history, three) is given to the peer, not tuned again for it
    "sb3-ppo-hist4-g999-500k": {"algorithm": "ppo", "sets": ["env.state_history=4"], "kwargs": {"gamma": 0.999},
                                "budget": 500_000, "groups": ["validation"]},
    # the peers on the chosen regime's whole env (the history, the lane charge, the ends at 50) and its discount,
    # against pre-hist4-g999-lane2-ends50-500k at equal env steps: SB3 PPO again, and SAC (PGDrive's strongest)
    "sb3-ppo-regime-500k": {"algorithm": "ppo", "sets": REGIME_ENV,
                            "kwargs": {"gamma": 0.999}, "budget": 500_000, "groups": ["validation"]},
    "sb3-sac-regime-500k": {"algorithm": "sac", "sets": REGIME_ENV,
                            "kwargs": {"gamma": 0.999}, "budget": 500_000, "groups": ["validation"]},
    # at gamma 0.999 SAC had learned nothing by 250k (route 0.02, half its episodes off the road at 0.5 km/h):
    # the discount is the peer's to tune as it was Pre-RL's (two values), so SAC at its default 0.99 as well
    "sb3-sac-regime-g99-500k": {"algorithm": "sac", "sets": REGIME_ENV,
                                "kwargs": {"gamma": 0.99}, "budget": 500_000, "groups": ["validation"]},
    # SAC's third setting: MetaDrive's own terminal terms (success +10, collision and off road -5) and no lane charge,
    # the env of pre-hist4-500k, at SB3's gamma 0.99: is it the regime's reward (a car that stands still pays nothing,
    # one that moves risks the 50-point ends and the lane charge) that kept SAC at a standstill?
    "sb3-sac-hist4-500k": {"algorithm": "sac", "sets": ["env.state_history=4"], "budget": 500_000,
                           "groups": ["validation"]},
    # the CNN row on the chosen regime where it applies to an image: the top-down 64 px view (the paper's
    # observation, adaptdrive's raster) with the lane charge 2.0, the ends at 50 and gamma 0.999, sigma0 0.22 and
    # the linear step-size decay; the ego history and the step limit in the state are state-vector entries the
    # view has no slot for (EnvConfig refuses them), so the horizon bootstraps as in the 500k screens. Two learner
    # threads: the CNN's update is 90 % of an iteration (59 s of 65 on one thread), while the workers wait
    "pre-cnn-regime-300k": {"overrides": [*LANE2, "inner.gamma=0.999", *ENDS50, "env.observation=topdown",
                                          "env.raster=adaptdrive", "sampler.learn_threads=2"],
                            "budget": 300_000, "groups": ["validation"]},
    # the map-pool size sweep on the chosen regime at its 500k screen's schedule: the seen family with its pool cut
    # to the first 8 or 100 of its 1,000 maps (the same 200 conditions, the same held-out groups); the whole pool
    # is that screen's own run (SWEEP_FULL), so it is not run again
    # (and a second seed of the smallest pool: 8 maps drove the held-out maps as well as 1,000, 0.84 against 0.86)
    **{f"pre-pool{n}{suffix}": {"overrides": [*LANE2, *HIST4_G999, *ENDS50, *extra], "pool": n, "budget": None,
                                "groups": ["validation"]}
       for n, suffix, extra in ((8, "", []), (100, "", []), (8, "-s1", ["seed=1"]))},
}
MAIN = ("pre", "pre-s1", "meta", "sb3-ppo", "sb3-sac", "pre-cnn")
#: The runs the figure draws when there are more than these (every run stays in the JSON and the tables): the
#: first regime, the chosen one at 500k / 3M / 5M (two seeds each), Meta-RL at parity, the peers' best, the CNN, the sweep.
FIGURE = ("pre", "pre-s1", "pre-hist4-g999-lane2-ends50-500k", "pre-hist4-g999-lane2-ends50-500k-s1",
          "pre-hist4-g999-lane2-ends50-time", "pre-hist4-g999-lane2-ends50-time-s1", "pre-hist4-g999-lane2-ends50-time-5m",
          "pre-hist4-g999-lane2-ends50-time-5m-s1", "meta-hist4-g999-500k", "sb3-ppo-regime-500k", "sb3-sac-hist4-500k",
          "pre-cnn-regime-300k", "pre-pool8", "pre-pool8-s1", "pre-pool100")
#: The pool sweep's whole-pool point (1,000 seen maps): the regime's 500k screen, the sweep's settings and budget.
SWEEP_FULL = ("pre-hist4-g999-lane2-ends50-500k", 1000)
#: Generated maps each worker keeps (env.map_cache): about 3 MB each (benchmarks/results/memory_metadrive_pool1000.json),
#: so 1.5 GB per worker; half of the seen pool, so about half the training resets find their map stored
#: (at a 0.41 hit rate Pre-RL ran at 0.85x the fixed-task loop, at the default 16 maps 0.79x: iteration_pool*.json).
MAP_CACHE = 500
#: Toy scale for --quick: small segments and batches, 3 episodes per group, 2 evaluation points.
QUICK = ["pretrain.segment_steps=128", "pretrain.tasks_per_iteration=4", "meta.meta_batch=2",
         "inner.segment_steps=64", "meta.outer_minibatches=2"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", nargs="+", default=list(MAIN), choices=list(METHODS),
                    help="methods to train (default: the six compared; pre-lane and the pool sweep on request)")
    ap.add_argument("--budget", type=int, default=0, help="env steps per method (0: each method's default)")
    ap.add_argument("--sweep-budget", type=int, default=500_000,
                    help="env steps of each pool-sweep run (500k: the schedule of its whole-pool run, SWEEP_FULL)")
    ap.add_argument("--eval-every", type=int, default=100_000, help="env steps between evaluations (at least "
                                                                   f"budget / {MAX_POINTS})")
    ap.add_argument("--episodes", type=int, default=100, help="evaluation episodes per group (distinct maps)")
    ap.add_argument("--tasks", default="drawn", help="the suite (a built-in name or a task file with these groups)")
    ap.add_argument("--root", default=str(ROOT / "runs" / "generalization"))
    ap.add_argument("--quick", action="store_true", help="toy budgets, 3 episodes per group (a few minutes)")
    ap.add_argument("--report-only", action="store_true", help="no training: collect the runs' evaluations")
    args = ap.parse_args()
    if args.quick:
        args.episodes, args.root, args.sweep_budget = 3, str(ROOT / "runs" / "generalization-quick"), 1024
        if args.methods == list(MAIN):
            args.methods = [*MAIN, "pre-pool8"]
    root = Path(args.root)
    return publish(root, args, train_all(root, args, train))


# ---------------------------------------------------------------------------------------- training
def budget_of(method: str, args: argparse.Namespace) -> int:
    """The env-step budget of a method: --budget, the sweep budget, or the method's default (toy with --quick)."""
    spec = METHODS[method]
    if args.quick:
        return 512 if method == "pre-cnn" else 1024
    if args.budget:
        return args.budget
    return args.sweep_budget if spec.get("pool") else spec["budget"]


def eval_every(method: str, args: argparse.Namespace) -> int:
    """Env steps between evaluation points: --eval-every, stretched so a run has at most MAX_POINTS."""
    return max(args.eval_every, budget_of(method, args) // MAX_POINTS) if not args.quick else 512


def tasks_file(method: str, root: Path, args: argparse.Namespace) -> str:
    """The suite of a method: --tasks, or for the pool sweep a copy whose seen pool has the first N seeds."""
    pool = METHODS[method].get("pool")
    if not pool:
        return args.tasks
    from adaptdrive.tasks import TaskSet, load_taskset

    data = load_taskset(args.tasks).to_dict()
    lo = data["seen"]["family"]["pool"]["seeds"][0]
    data["seen"] = copy.deepcopy(data["seen"])
    data["seen"]["family"]["pool"]["seeds"] = [lo, lo + pool - 1]
    data["name"] = f"{data['name']}-pool{pool}"
    path = root / f"{data['name']}.yaml"
    TaskSet.from_dict(data).to_yaml(path)  # validated: the pools stay disjoint
    return str(path)


def train(method: str, root: Path, args: argparse.Namespace) -> None:
    """Train one method with its evaluations (resumed when its run exists)."""
    spec = METHODS[method]
    tasks = tasks_file(method, root, args)
    groups = (*GROUPS, *spec.get("groups", ()))
    sets = [f"tasks={tasks}", "run.eval_groups=[" + ", ".join(groups) + "]", f"run.eval_group_episodes={args.episodes}",
            f"env.map_cache={MAP_CACHE}"]
    sets += QUICK if args.quick else []
    budget = budget_of(method, args)
    ns = argparse.Namespace(**{**vars(args), "eval_every": eval_every(method, args)})
    if "algorithm" in spec:
        kw = spec.get("kwargs", {})
        sac = lambda venv: sac_model(venv, quick=args.quick, **kw)  # noqa: E731
        ppo = lambda venv: ppo_model(venv, **kw)  # noqa: E731
        run_sb3(method, root, ns, make_model=sac if spec["algorithm"] == "sac" else ppo,
                algorithm=spec["algorithm"], evaluation=group_evaluation(tasks, args.episodes, groups), budget=budget,
                sets=(*sets, *spec.get("sets", ())))
    else:
        run_adaptdrive(method, root, ns, overrides=[*spec["overrides"], *FAMILY, *sets], budget=budget)
    done = root / method / MEASURED_BY
    if not done.exists():  # the invocation that finished the run (a resumed one included)
        done.write_text(json.dumps(provenance()) + "\n")


def sac_model(venv: Any, seed: int = 0, quick: bool = False, gamma: float = 0.99) -> Any:
    """SB3 SAC: MLP 256x256, replay buffer 200k (saved with each evaluation, for resuming), batch 256, 10k random steps."""
    from stable_baselines3 import SAC

    return SAC("MlpPolicy", venv, learning_rate=3e-4, buffer_size=200_000, batch_size=256, gamma=gamma, tau=0.005,
               learning_starts=256 if quick else 10_000, train_freq=1, gradient_steps=1, seed=seed, device="cpu",
               verbose=0, policy_kwargs={"net_arch": [256, 256]})


def group_evaluation(tasks: str, episodes: int, groups: tuple[str, ...] = GROUPS) -> Any:
    """``evaluate(act, sampler, env_steps) -> row`` of another library's policy on the groups' evaluation episodes.

    The same scenarios as adaptdrive's learners drive (:func:`adaptdrive.experiment.group_scenarios`),
    run by :func:`adaptdrive.learn.evaluate.evaluate_episodes`; the row holds each group's summary
    under ``groups`` and the held-out group's success and route completion at the top (for the
    progress line).
    """
    from adaptdrive.experiment import group_scenarios
    from adaptdrive.learn.evaluate import evaluate_episodes, group_summary
    from adaptdrive.tasks import load_taskset

    taskset = load_taskset(tasks)
    plans = {g: group_scenarios(taskset, g, episodes) for g in groups}

    def evaluate(act: Any, sampler: Any, steps: int) -> dict[str, Any]:
        out: dict[str, Any] = {"groups": {}}
        for g, (scenarios, reset) in plans.items():
            t0 = time.time()
            rows = evaluate_episodes(lambda ix: act, sampler, scenarios, seed=reset)
            out["groups"][g] = {**group_summary(rows), "eval_s": round(time.time() - t0, 2)}
        head = out["groups"][GROUPS[0]]
        return {**out, "success_rate": head["success_rate"], "route_completion": head["route_completion"]}

    return evaluate


# ---------------------------------------------------------------------------------------- results
#: Fields of a group's summary kept in the curves and the table.
FIELDS = ("success_rate", "success_interval", "clean_success_rate", "route_completion", "collision_rate",
          "off_road_rate", "opposite_lane_fraction", "centre_line_fraction", "sidewalk_fraction", "mean_speed_kmh",
          "maps", "episodes", "eval_s")


def group_curves(root: Path, method: str) -> dict[str, Any]:
    """Per group, the evaluation points of one method's run (env steps and :data:`FIELDS`), and its map-cache stats."""
    sb3 = "algorithm" in METHODS[method]
    path = root / method / ("evals.jsonl" if sb3 else "metrics.jsonl")
    if not path.exists():
        return {}
    rows = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
    points: dict[str, list[dict[str, Any]]] = {g: [] for g in GROUPS}
    for r in rows:
        if sb3 and r.get("kind") == "eval-summary":
            for g, s in r.get("groups", {}).items():
                points.setdefault(g, []).append({"env_steps": r["env_steps"], **s})
        elif r.get("kind") == "eval-group-summary":
            points.setdefault(r["group"], []).append(r)
    out: dict[str, Any] = {"curves": {}}
    for g, pts in points.items():
        pts = sorted({p["env_steps"]: p for p in pts}.values(), key=lambda p: p["env_steps"])  # a resume's repeat: last
        if pts:
            out["curves"][g] = {k: [p.get(k) for p in pts] for k in ("env_steps", *FIELDS)}
            out.setdefault("final", {})[g] = {k: pts[-1].get(k) for k in ("env_steps", *FIELDS)}
    if not out["curves"]:
        return {}  # a run before its first evaluation point (e.g. one still training) has nothing to report
    cache = [r for r in rows if r.get("kind") == "env-stats"]
    if cache:
        out["map_cache"] = {k: cache[-1].get(k) for k in ("hit_rate", "reset_s_hit_mean", "reset_s_miss_mean",
                                                           "resets", "map_cache")}
    wall = _sb3_wall(root, method) if sb3 else _wall(root, method)
    if wall is not None:
        out["train_wall_s"] = wall
    sel = selected_point(out["curves"])
    if sel is not None:
        out["selected"] = sel
    if (root / method / MEASURED_BY).exists():
        out["measured_by"] = json.loads((root / method / MEASURED_BY).read_text())
    return out


#: The group a run's evaluation point is chosen on (:func:`selected_point`): never one that is reported as held out.
SELECT_ON = "validation"


def selected_point(curves: dict[str, Any], on: str = SELECT_ON) -> dict[str, Any] | None:
    """The evaluation point a run would ship if its checkpoint were chosen on ``on`` (early stopping on validation).

    The point with the highest ``on`` success (the earliest of a tie: the fewest env steps), and every
    group's success, interval and clean success there. The held-out groups are read at that point, never
    used to choose it; None where the run has no ``on`` curve or its points differ from the others'.
    """
    cur = curves.get(on)
    if not cur or not cur["env_steps"]:
        return None
    best = max(range(len(cur["env_steps"])), key=lambda i: (cur["success_rate"][i], -i))
    steps = cur["env_steps"][best]
    out: dict[str, Any] = {"on": on, "env_steps": steps, "points": len(cur["env_steps"])}
    for g, c in curves.items():
        if steps in c["env_steps"]:
            i = c["env_steps"].index(steps)
            out[g] = {k: c[k][i] for k in ("success_rate", "success_interval", "clean_success_rate")}
    return out


def _sb3_wall(root: Path, method: str) -> float | None:
    p = root / method / "wall.json"
    return json.loads(p.read_text())["train_s"] if p.exists() else None


def table(data: dict[str, Any]) -> str:
    """Markdown table of every method's last evaluation per group: success [95 %], clean success, lane fractions."""
    lines = ["| method | env steps | group | success [95%] | clean | route | collision | off road | "
             "opposite lane | centre line | sidewalk | maps |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m, c in data["methods"].items():
        for g, f in (c.get("final") or {}).items():
            lo, hi = f["success_interval"] or (None, None)
            lines.append(f"| {m} | {f['env_steps']} | {g} | {f['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] | "
                         f"{_num(f.get('clean_success_rate'))} | {_num(f['route_completion'])} | "
                         f"{_num(f['collision_rate'])} | {_num(f['off_road_rate'])} | "
                         f"{_num(f.get('opposite_lane_fraction'), 3)} | {_num(f.get('centre_line_fraction'), 3)} | "
                         f"{_num(f.get('sidewalk_fraction'), 3)} | {f['maps']} |")
    return "\n".join(lines)


def selected_table(data: dict[str, Any]) -> str:
    """Markdown table of each run's point chosen on validation (:func:`selected_point`), beside its last point."""
    lines = [f"| method | chosen on {SELECT_ON} at | of points | " + " | ".join(f"{g} there [95%]" for g in GROUPS)
             + " | heldout at the end |", "|---|---|---|" + "---|" * len(GROUPS) + "---|"]
    for m, c in data["methods"].items():
        sel = c.get("selected")
        if not sel:
            continue
        cells = []
        for g in GROUPS:
            f = sel.get(g)
            cells.append("-" if not f else f"{f['success_rate']:.2f} [{f['success_interval'][0]:.2f}, "
                                           f"{f['success_interval'][1]:.2f}]")
        end = (c.get("final") or {}).get("heldout")
        lines.append(f"| {m} | {sel['env_steps']} | {sel['points']} | " + " | ".join(cells)
                     + f" | {_num(end and end['success_rate'])} |")
    return "\n".join(lines)


def _num(v: Any, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def sweep(data: dict[str, Any]) -> dict[str, Any]:
    """The pool-size sweep: per pool size, the held-out and seen success of its last evaluation."""
    out = {}
    for m, c in data["methods"].items():
        # keyed by the pool size, and a second seed by its name's suffix ("8", "8-s1"; the whole pool "1000")
        key = str(SWEEP_FULL[1]) if m == SWEEP_FULL[0] else m.removeprefix("pre-pool") if METHODS[m].get("pool") else None
        if key and c.get("final"):
            fields = ("env_steps", "success_rate", "success_interval")
            out[key] = {"method": m, **{g: {k: c["final"][g][k] for k in fields} for g in c["final"]}}
    return out


def carry_previous(data: dict[str, Any], previous: Path) -> None:
    """Keep the earlier results of methods that have no run under this root (run directories do not travel).

    A method measured by an earlier invocation whose run directory is gone (another machine, another
    root) keeps its curves from the JSON it wrote, marked ``"from_previous": {"date", "command"}``,
    so one result file can hold seeds run in different sessions; a method with a run here is
    always re-collected from it.
    """
    if not previous.exists():
        return
    old = json.loads(previous.read_text())
    for m, c in old.get("methods", {}).items():
        if m in data["methods"] and not data["methods"][m].get("curves") and c.get("curves"):
            origin = (c.get("from_previous") or c.get("measured_by")
                      or {"date": old.get("date"), "command": old.get("command")})
            data["methods"][m] = {**c, "from_previous": origin}


def publish(root: Path, args: argparse.Namespace, walls: dict[str, float]) -> int:
    """Collect every method's evaluations into the JSON, the table and the figure."""
    data: dict[str, Any] = {"suite": args.tasks, "episodes_per_group": args.episodes, "groups": list(GROUPS),
                            "root": str(root), "this_invocation_wall_s": walls,
                            "methods": {m: {"budget": budget_of(m, args), "eval_every": eval_every(m, args),
                                            **group_curves(root, m)} for m in METHODS}}
    name = "generalization_quick" if args.quick else "generalization"
    carry_previous(data, RESULTS / f"{name}.json")
    for c in data["methods"].values():  # a carried result from before the selected point was recorded gets it too
        if c.get("curves") and "selected" not in c and (sel := selected_point(c["curves"])) is not None:
            c["selected"] = sel
    data["sweep"] = sweep(data)
    data["table"] = table(data)
    data["selected_table"] = selected_table(data)
    path = write_result(name, data)
    plot(data, RESULTS / f"{name}.png")
    print(data["table"])
    print(data["selected_table"])
    print(f"wrote {path}")
    return 0


def plot(data: dict[str, Any], out: Path) -> None:
    """Mean-action success (95 % band) against env steps, one panel per group: the :data:`FIGURE` runs (all if few)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [m for m in data["methods"] if len(data["methods"]) <= len(FIGURE) or m in FIGURE]
    rows = (len(shown) + 2) // 3
    fig, axes = plt.subplots(1, len(GROUPS), figsize=(5.2 * len(GROUPS), 4.0 + 0.3 * rows), sharey=True)
    colours = plt.get_cmap("tab20").colors
    for ax, g in zip(axes, GROUPS, strict=True):
        for k, m in enumerate(shown):
            cur = data["methods"][m].get("curves", {}).get(g)
            if not cur:
                continue
            x = cur["env_steps"]
            (line,) = ax.plot(x, cur["success_rate"], "-", marker=".", label=m, color=colours[k % len(colours)])
            ax.fill_between(x, [i[0] for i in cur["success_interval"]], [i[1] for i in cur["success_interval"]],
                            color=line.get_color(), alpha=0.12)
        ax.set_title(f"{g} ({data['episodes_per_group']} episodes, distinct maps)", fontsize=10)
    finish_success_figure(fig, axes, "success rate (mean action), 95% interval", out, shared_legend=True)


if __name__ == "__main__":
    raise SystemExit(main())
