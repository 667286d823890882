"""The paper's reward: a weighted sum of progress, speed, damage and overlap terms.

Computed by adaptdrive from backend-neutral :class:`~adaptdrive.envs.base.StepEvents` (never a
simulator's built-in reward), after the CARLA 0.8 "CoRL2017" reward the paper used::

    r_t = w_progress * clip(d_{t-1} - d_t, -10, 10)          # metres travelled toward the target
        + w_speed    * (v_t - v_{t-1})                        # km/h
        - w_damage   * (damage_t - damage_{t-1})              # collision damage (or a proxy)
        - w_sidewalk * (sidewalk_t - sidewalk_{t-1})          # fraction of the car on the sidewalk
        - w_opposite * (opposite_t - opposite_{t-1})          # fraction in the opposite lane

Terminal terms (``success`` bonus, ``collision`` and ``off_road`` penalties, each once per
episode) are optional and 0 by default, as in the paper.

**A per-step lane charge** (``opposite_step``, ``sidewalk_step``; 0 by default, not in the paper)
charges the overlap *itself* at every step, not only its increase::

        - w_opposite_step * opposite_t                       # 0.5 on the centre line, 1 in the opposite lane
        - w_sidewalk_step * sidewalk_t                       # 0.5 on the edge line, 1 on the sidewalk

With the paper's change-of-overlap terms a car that has moved onto the centre line pays once and
then nothing more for staying there (the shipped Pre-RL policy drove on the yellow line); the
per-step charge keeps costing while it stays. ``w_opposite_step = 0.2`` makes a step on the line
cost about as much as 0.1 m of progress earns (measured: the car drove on the line more, not less);
at 2.0 a step there costs more than the ~0.8 m a step at 30 km/h earns, and Pre-RL on the drawn
suite kept to its lane (0.5 % of steps on the line at 500k env steps; docs/results.md, "The per-step
lane charge"). The default stays 0, the paper's reward. The paper ends episodes only at the
target or on a collision; adaptdrive also ends them off road by default
(``EnvConfig.terminate_off_road``): MetaDrive has no drivable ground beyond the sidewalk, and with
the paper's *change*-of-overlap terms a car that stays off road pays nothing more after the step it
left the road, so a continuing off-road episode is only wasted samples. ``off_road`` prices that
end where a user wants it priced (see docs/architecture.md, "Observations, episode end and reward").
"""

from __future__ import annotations

from dataclasses import dataclass

from adaptdrive.schema import field


@dataclass
class RewardWeights:
    """Weights of the reward terms (defaults: the CoRL2017 reward of the module docstring)."""

    progress: float = field(1.0, doc="weight of metres travelled toward the target per step", ge=0)
    progress_clip: float = field(10.0, doc="clip of the per-step progress term in metres", gt=0)
    speed: float = field(0.05, doc="weight of the change of speed in km/h", ge=0)
    damage: float = field(0.00002, doc="weight of the increase of collision damage", ge=0)
    sidewalk: float = field(2.0, doc="weight of the increase of the sidewalk-overlap fraction", ge=0)
    opposite: float = field(2.0, doc="weight of the increase of the opposite-lane-overlap fraction", ge=0)
    success: float = field(0.0, doc="bonus on reaching the target (0 in the paper)", ge=0)
    collision: float = field(0.0, doc="penalty on a collision, on top of damage (0 in the paper)", ge=0)
    off_road: float = field(0.0, doc="penalty on leaving the road (0: not in the paper, whose episodes go on off road)", ge=0)
    opposite_step: float = field(0.0, doc="per-step charge of the opposite-lane overlap itself (0.5 on the centre "
                                          "line, 1 in the opposite lane); 0: off, the paper's reward", ge=0)
    sidewalk_step: float = field(0.0, doc="per-step charge of the sidewalk overlap itself (0.5 on the edge line, 1 on "
                                          "the sidewalk); 0: off, the paper's reward", ge=0)


TERMS = ("progress", "speed", "damage", "sidewalk", "opposite", "success", "collision", "off_road", "opposite_step",
         "sidewalk_step")


def reward_terms(prev: "StepEventsLike", cur: "StepEventsLike", w: RewardWeights) -> dict[str, float]:
    """Each weighted reward term of one step; their sum is the reward (see module docstring)."""
    progress = max(-w.progress_clip, min(w.progress_clip, prev.distance_to_target - cur.distance_to_target))
    return {
        "progress": w.progress * progress,
        "speed": w.speed * (cur.speed_kmh - prev.speed_kmh),
        "damage": -w.damage * max(0.0, cur.collision_damage - prev.collision_damage),
        "sidewalk": -w.sidewalk * (cur.sidewalk_overlap - prev.sidewalk_overlap),
        "opposite": -w.opposite * (cur.opposite_overlap - prev.opposite_overlap),
        "success": w.success * float(cur.arrived and not prev.arrived),
        "collision": -w.collision * float(cur.collided and not prev.collided),
        "off_road": -w.off_road * float(cur.off_road and not prev.off_road),
        # -(w x overlap) is -0.0 at weight 0, and x + -0.0 == x bit for bit: off, the sum is the paper's exactly
        "opposite_step": -w.opposite_step * cur.opposite_overlap,
        "sidewalk_step": -w.sidewalk_step * cur.sidewalk_overlap,
    }


def reward(prev: "StepEventsLike", cur: "StepEventsLike", w: RewardWeights) -> tuple[float, dict[str, float]]:
    """The reward of one step and its terms (the terms add up to the reward exactly)."""
    terms = reward_terms(prev, cur, w)
    return float(sum(terms[k] for k in TERMS)), terms


class StepEventsLike:  # pragma: no cover - typing aid only
    distance_to_target: float
    speed_kmh: float
    collision_damage: float
    sidewalk_overlap: float
    opposite_overlap: float
    arrived: bool
    collided: bool
    off_road: bool
