"""demo.md's wording (adaptdrive/demo.py) without a simulator: its unit follows the config's evaluation points
(env steps under adapt.eval_steps, updates under adapt.eval_at), and it states the rule and where it comes from."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from adaptdrive import demo
from adaptdrive.config import AdaptConfig, load_config
from adaptdrive.tasks import DrivingTask

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = yaml.safe_load((ROOT / "adaptdrive" / "configs" / "demo.yaml").read_text())
OUTCOME = {"ended": "truncated", "steps": 300, "reward": 1.0}


def _cell(success: float, route: float) -> dict:
    return {"success": {"mean": success, "lo": 0.0, "hi": 1.0, "n": 3},
            "route_completion": {"mean": route, "lo": route, "hi": route, "n": 3}}


def _results(points: list[int], unit: str) -> dict:
    cells = {str(p): _cell(p / points[-1], 0.5 + p / points[-1] / 4) for p in points}
    return {"evaluation_unit": unit, "evaluations": {"pre": {"unseen": cells}, "rand": {"unseen": cells}},
            "adaptation": {m: {"unseen": {"pooled": {}}} for m in ("pre", "rand")}}


def _render(overrides: list[str], results: dict) -> str:
    cfg = load_config(None, overrides, base=SHIPPED)
    rules = {m: cfg.adapt.for_method(m) for m in ("pre", "rand")}
    return demo.demo_markdown(cfg, DrivingTask(name="unseen-x", horizon=300), "unseen", {}, [], "pre", OUTCOME,
                              OUTCOME, results, {"total": 1.0}, gif_name="before_after.gif", updates=3, rules=rules)


def test_shipped_rule_is_the_one_the_validation_selection_chose() -> None:
    chosen = json.loads((ROOT / demo.SELECTION["record"]).read_text())["chosen"]
    assert chosen["pre"]["label"] == chosen["rand"]["label"] == demo.SELECTION["label"]
    assert chosen["pre"]["rule"] == chosen["rand"]["rule"]
    recorded, shipped = chosen["pre"]["rule"], demo.shipped_rule()
    assert {k: shipped[k] for k in recorded} == recorded
    # a rule key added after the selection ran (anchor_kl) is at its default, off, as the selection ran it
    defaults = AdaptConfig().rule_dict()
    assert all(shipped[k] == defaults[k] for k in shipped if k not in recorded)
    assert SHIPPED["adapt"]["eval_steps"] and not SHIPPED["adapt"].get("eval_at")


def test_demo_md_speaks_in_env_steps_and_names_the_selected_rule() -> None:
    text = _render([], _results([0, 2000, 4000, 6000], "env_steps"))
    assert "| method | mean-action success, 0 env steps (zero-shot) | after 6,000 env steps | " in text
    assert "route completion, 0 → 6,000 env steps" in text
    assert "at 0, 2,000, 4,000, 6,000 env steps" in text and "2,000 per update (3 updates)" in text
    assert "| Pre-RL | 0 % [0, 100] (n=3) | 100 % [0, 100] (n=3) | 0.50 → 0.75 |" in text
    assert '"rule": "ppo"' in text and '"target_kl": 0.02' in text and '"optimizer": "adam"' in text
    assert "validation tasks only chose" in text and demo.SELECTION["record"] in text
    assert "updates |" not in text and "today's test-time rule" not in text


def test_demo_md_with_the_old_rule_set_back_speaks_in_updates_and_says_it_is_not_the_selected_one() -> None:
    old = ["adapt.rule=nn-controller", "adapt.steps_per_update=20", "adapt.lr=0.0078", "adapt.critic_lr=0.0039",
           "adapt.max_kl=0.01", "adapt.target_kl=0", "adapt.eval_steps=[]", "adapt.eval_at=[0,100,300]"]
    text = _render(old, _results([0, 100, 300], "updates"))
    assert "| method | mean-action success, 0 updates (zero-shot) | after 300 updates | " in text
    assert "after [0, 100, 300] updates" in text and "20 per update (300 updates)" in text
    assert '"rule": "nn-controller"' in text and "not the validation-selected rule" in text
    assert "env steps (zero-shot)" not in text
