"""Run-level faults: a sampler that keeps failing stops the run with a clear error and a usable
checkpoint; non-finite updates never reach the parameters."""

from __future__ import annotations

import pytest
import torch

from adaptdrive.config import load_config
from adaptdrive.errors import UserError, WorkerError
from adaptdrive.experiment import open_experiment
from adaptdrive.rundir import load_checkpoint_file


def _cfg(tmp_path):
    return load_config(None, ["tasks=point", "env.backend=point", "sampler.kind=inline", "sampler.num_workers=2",
                              "inner.segment_steps=20", "meta.meta_batch=2", "meta.iterations=5",
                              "model.channels=[4,8]", "model.hidden=16", f"run.root={tmp_path}", "run.name=r",
                              "run.tensorboard=false"])


def test_worker_failures_stop_the_run_with_a_usable_checkpoint(tmp_path):
    exp = open_experiment(_cfg(tmp_path), "meta-train", quiet=True)
    real = exp.sampler.collect
    calls = {"n": 0}

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 4:  # iterations 0 and 1 collect twice each, then the workers "die for good"
            raise WorkerError("worker 1 crashed 6 times (max_restarts=5)")
        return real(*args, **kwargs)

    exp.sampler.collect = flaky
    with pytest.raises(UserError) as info:
        exp.train("meta-train", 0)
    msg = str(info.value)
    assert "stopped at iteration 2" in msg and "--resume" in msg and "crashed" in msg
    state = load_checkpoint_file(exp.run.checkpoint_path("meta-train", 0))
    assert state["iteration"] == 2
    exp.close()
    # the checkpoint is usable: a resume continues from iteration 2 to the end
    exp2 = open_experiment(_cfg(tmp_path), "meta-train", resume=str(tmp_path / "r"), quiet=True)
    exp2.train("meta-train", 0)
    exp2.close()
    assert load_checkpoint_file(exp2.run.checkpoint_path("meta-train", 0))["iteration"] == 5


def test_nan_rewards_are_rejected_and_parameters_stay_finite(tmp_path):
    exp = open_experiment(_cfg(tmp_path), "meta-train", quiet=True)
    real = exp.sampler.collect

    def poisoned(*args, **kwargs):
        segs = real(*args, **kwargs)
        for s in segs:
            s.rewards[:] = float("nan")
        return segs

    exp.sampler.collect = poisoned
    learner = exp._learner("meta-train", 0)
    before = {k: v.detach().clone() for k, v in learner.params()[0].items()}
    stats = learner.iteration(exp.sampler, exp.taskset.seen[:2], seed=0)
    assert stats.as_dict()["meta/rejected"] == 1
    after = learner.params()[0]
    assert all(torch.equal(before[k], after[k]) for k in before)
    exp.close()


def test_adaptation_backs_off_after_non_finite_updates(tmp_path):
    from adaptdrive.errors import NonFiniteError
    from adaptdrive.learn.adapt import adapt_streams
    from adaptdrive.learn.baselines import random_init

    cfg = load_config(None, ["tasks=point", "env.backend=point", "sampler.kind=inline", "sampler.num_workers=1",
                             "model.channels=[4,8]", "model.hidden=16", "adapt.steps=200", "adapt.steps_per_update=20",
                             f"run.root={tmp_path}", "run.name=a", "run.tensorboard=false"])
    exp = open_experiment(cfg, "adapt", quiet=True)
    nets = exp.networks(0)
    init = random_init(nets, 0)
    real = exp.sampler.collect
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        calls["n"] += 1
        segs = real(*args, **kwargs)
        if calls["n"] in (2, 3):
            segs[0].rewards[:] = float("nan")
        return segs

    exp.sampler.collect = poisoned
    res = adapt_streams(nets, [init], exp.sampler, [exp.taskset.unseen[0]], cfg.inner, cfg.adapt, seed=0)[0]
    assert res.rejected == 2 and res.updates == 8
    assert all(torch.isfinite(v).all() for v in res.theta.values())
    exp.sampler.collect = lambda *a, **k: [(lambda s: (s.rewards.fill(float("nan")), s)[1])(s) for s in real(*a, **k)]
    with pytest.raises(NonFiniteError, match="lower the step sizes"):
        adapt_streams(nets, [init], exp.sampler, [exp.taskset.unseen[0]], cfg.inner, cfg.adapt, seed=0)
    exp.close()
