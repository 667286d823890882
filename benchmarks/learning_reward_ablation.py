"""Reward ablation of the learning benchmark: Pre-RL with the paper's reward alone vs plus MetaDrive's terminal values (from the two runs)."""
import json
import sys

sys.path.insert(0, "benchmarks")
from _common import write_result


def rows(run):
    return [json.loads(ln) for ln in open(f"runs/learning/{run}/metrics.jsonl") if "\"eval-summary\"" in ln]
out = {}
for label, run in (("paper_reward", "pre-state-paperreward"), ("paper_reward_plus_terminal_10_5_5", "pre")):
    r = [x for x in rows(run) if x["env_steps"] <= 204800]
    out[label] = {"run": f"runs/learning/{run}", "env_steps": [x["env_steps"] for x in r],
                  "success_rate": [x["success_rate"] for x in r], "collision_rate": [x["collision_rate"] for x in r],
                  "off_road_rate": [x["off_road_rate"] for x in r], "speed_kmh": [x["mean_speed_kmh"] for x in r]}
    for k in ("success_rate", "collision_rate", "off_road_rate", "speed_kmh"):
        out[label][f"mean_{k}"] = sum(out[label][k]) / len(out[label][k])
write_result("learning_reward_ablation", {"note": "Pre-RL, state observation, configs/learning.yaml, first 204,800 env steps; "
             "the same run settings except env.reward (success/collision/off_road 0/0/0 vs 10/5/5)", "variants": out})
print({k: {m: round(v[m], 3) for m in v if m.startswith("mean_")} for k, v in out.items()})
