"""``run.train_from``: a compare that takes over another run's finished training and selection.

A longer adaptation budget, more evaluation points or other groups do not change what the training
stages and the validation selection of a ``compare`` produce, yet a new run would spend hours
recomputing them. With ``run.train_from: RUN_DIR`` a new ``compare`` copies, for each of its seeds,
the source run's finished ``meta-train`` / ``pretrain`` stages (the checkpoints, kept ``-selected``
ones included, the stage's metrics rows, its collapse verdict and its compute) and, when it was made
from the same first seed's checkpoints under the same selection settings, the finished selection
(``<run>/select/``), then runs only what is left.

Taking over is refused, with the first key that differs, unless the source was configured to train
exactly as this run would: the config sections ``tasks``, ``env``, ``model``, ``inner``, ``meta``,
``pretrain`` and the training evaluations of ``run`` (:data:`TRAINING_RUN_KEYS`) must be equal; the
selection also needs equal ``adapt.select`` and equal adaptation settings that the selection stage
inherits (:func:`adaptdrive.experiment.selection_adapt`). The task suite is compared by its definition as well as its
name: a run records its suite's :meth:`~adaptdrive.tasks.TaskSet.digest` at creation (``suite_digest`` in run.json),
and a source whose suite was edited since is refused; a source made before runs recorded it (paper-embedded v5) is
checked by name only.
Stages this run has already started or finished are never replaced; unfinished stages of the source
are trained here. Once every stage is taken (or trained), a resumed run no longer reads the source,
which may then have moved. run.json records the source, its commit and the stages taken (``train_from``).
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

from adaptdrive.config import ExperimentConfig, load_config
from adaptdrive.errors import UserError
from adaptdrive.experiment import PRE_METHODS, selection_adapt
from adaptdrive.rundir import RunDir

#: the ``run`` keys that shape a training stage's outputs (its evaluation rows and kept checkpoints).
TRAINING_RUN_KEYS = ("eval_every", "eval_episodes", "eval_tasks", "eval_groups", "eval_group_episodes", "select_on")


def training_view(cfg: ExperimentConfig) -> dict[str, Any]:
    """What decides a training stage's outputs, as a nested dict (:func:`first_difference` compares two)."""
    view = {k: dataclasses.asdict(getattr(cfg, k)) for k in ("env", "model", "inner", "meta", "pretrain")}
    view["tasks"] = cfg.tasks
    view["run"] = {k: getattr(cfg.run, k) for k in TRAINING_RUN_KEYS}
    return view


def first_difference(a: Any, b: Any, prefix: str = "") -> tuple[str, Any, Any] | None:
    """The first dotted key where the nested values ``a`` and ``b`` differ, with both values; None when equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b), key=str):
            found = first_difference(a.get(key), b.get(key), f"{prefix}.{key}" if prefix else str(key))
            if found:
                return found
        return None
    return None if a == b else (prefix, a, b)


def training_phases(cfg: ExperimentConfig) -> list[str]:
    """The training phases a compare of ``cfg`` runs."""
    methods = cfg.adapt.methods
    return [p for p, needed in (("meta-train", "meta" in methods), ("pretrain", bool(set(PRE_METHODS) & set(methods))))
            if needed]


def import_training(exp: Any, source: str | Path) -> list[str]:
    """Copy ``source``'s finished training stages (and selection) that ``exp``'s compare would recompute.

    Args:
        exp: the :class:`adaptdrive.experiment.Experiment` of the new compare.
        source: the run directory to take over from (``run.train_from``).

    Returns:
        The stages taken over by this call (``pretrain/seed0``, ``select``, ...); empty when there is
        nothing (left) to take.

    Raises:
        UserError: ``source`` is no run directory, is this run, or was configured to train (or
            select) otherwise than this run: the message names the first key that differs.
    """
    mine = exp.run.done_stages()
    wanted = {f"{p}/seed{s}" for s in exp.cfg.seeds for p in training_phases(exp.cfg)}
    if exp.cfg.adapt.select is not None:
        wanted.add("select")
    if wanted <= mine:  # a resumed run that took (or trained) everything already: the source is not read again
        return []
    src = RunDir(Path(source))
    if not (src.path / "run.json").is_file() or not (src.path / "config.yaml").is_file():
        raise UserError(f"run.train_from: {source} is not an adaptdrive run directory (no run.json / config.yaml)")
    if src.path.resolve() == exp.run.path.resolve():
        raise UserError(f"run.train_from: {source} is this run itself; name another run directory")
    theirs = load_config(src.path / "config.yaml")
    diff = first_difference(training_view(theirs), training_view(exp.cfg))
    if diff:
        key, was, now = diff
        raise UserError(f"run.train_from: {source} trained with {key} = {was!r}, this config has {now!r}; its "
                        f"training is not this run's to take over (make the two equal, or unset run.train_from)")
    done = src.done_stages()
    info = src.info()
    digest = exp.taskset.digest()
    if info.get("suite_digest") not in (None, digest):
        raise UserError(f"run.train_from: {source} trained on task suite {exp.taskset.name!r} as it was defined "
                        f"then; its definition has changed since (suite digest {info['suite_digest'][:12]} there, "
                        f"{digest[:12]} now), so its training is not this run's to take over")
    taken: list[str] = []
    for seed in exp.cfg.seeds:
        for phase in training_phases(exp.cfg):
            stage = f"{phase}/seed{seed}"
            if stage not in done or stage in mine or exp.run.checkpoint_path(phase, seed).exists():
                continue
            _copy_stage(src, exp.run, phase, seed, info)
            taken.append(stage)
    first = exp.cfg.seeds[0] if exp.cfg.seeds else None
    record = exp.run.info().get("train_from") or {}
    own = set(record.get("stages", [])) | set(taken)
    trained_from_source = first is not None and all(f"{p}/seed{first}" in own for p in training_phases(exp.cfg))
    if (exp.cfg.adapt.select is not None and "select" in done and "select" not in mine and trained_from_source
            and info.get("selection_trained_seed", first) == first and (src.path / "select" / "selection.json").is_file()):
        why = _selection_difference(theirs, exp.cfg)
        if why:
            exp.say(f"run.train_from: the selection of {source} is not taken over ({why}); it runs here")
        else:
            target = exp.run.path / "select"
            if target.exists():  # an unfinished selection of this run: the source's finished one replaces it
                shutil.rmtree(target)
            shutil.copytree(src.path / "select", target)
            compute = exp.run.info().get("compute") or {}
            if "select" in (info.get("compute") or {}):
                compute["select"] = dict(info["compute"]["select"])
            exp.run.update_info(compute=compute)
            exp.run.mark_done("select")
            taken.append("select")
    if taken:
        exp.run.update_info(train_from={"source": str(src.path.resolve()), "git_commit": info.get("git_commit"),
                                        "stages": sorted(own | set(taken))})
        exp.say(f"run.train_from: took over {', '.join(taken)} from {source}")
    return taken


def _selection_difference(theirs: ExperimentConfig, mine: ExperimentConfig) -> str:
    """Why ``theirs``'s selection is not the one ``mine`` would run ('' when it is)."""
    def view(cfg: ExperimentConfig) -> dict[str, Any]:
        if cfg.adapt.select is None:
            return {"adapt.select": None}
        return {"adapt.select": dataclasses.asdict(cfg.adapt.select), "adapt": dataclasses.asdict(selection_adapt(cfg.adapt))}

    diff = first_difference(view(theirs), view(mine))
    return "" if diff is None else f"{diff[0]} = {diff[1]!r} there, {diff[2]!r} here"


def _copy_stage(src: RunDir, dst: RunDir, phase: str, seed: int, info: dict[str, Any]) -> None:
    """One finished training stage of ``src`` into ``dst``: checkpoints, rows, collapse verdict, compute; then done."""
    for tag in ("", "selected"):
        path = src.checkpoint_path(phase, seed, tag)
        if path.is_file():
            dst.ckpt_dir.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, dst.checkpoint_path(phase, seed, tag))
    mine = lambda r: r.get("phase") == phase and r.get("seed") == seed  # noqa: E731
    rows = [r for r in src.rows() if mine(r)]
    dst.truncate_metrics(lambda r: not mine(r))  # rows of a stage killed here before its first checkpoint
    dst.append_rows(rows)  # as written there (no TensorBoard events: the source has its own)
    stage = f"{phase}/seed{seed}"
    verdict = (info.get("collapsed") or {}).get(stage)
    if verdict is not None:
        dst.update_info(collapsed={**(dst.info().get("collapsed") or {}), stage: verdict})
    last = max((r for r in rows if r.get("kind") == "iteration"), key=lambda r: r.get("iteration", 0), default=None)
    if last is not None:  # the stage's own compute: its cumulative training wall and env steps
        dst.add_compute(phase, float(last.get("wall_s", 0.0)), int(last.get("env_steps", 0)))
    dst.mark_done(stage)
