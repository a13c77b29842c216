"""The local controller: reach a chosen subgoal with low-level actions (turn to face it, then forward).

Turns are the nearest whole number of 15-degree steps; forward steps are the nearest whole number of
0.25 m steps, and a collision ends the approach (the agent stays where it stopped). This is the simple
controller of the discrete-to-continuous transfer setting: the decision is the subgoal, not the steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import wrap_angle
from .env import Action, ContinuousEnv


@dataclass
class Approach:
    actions: int  # low-level actions executed
    distance: float  # metres actually moved
    collided: bool
    positions: list[np.ndarray]  # positions after every forward step


def actions_to(rel_heading: float, distance: float, turn: float = math.radians(15.0), step: float = 0.25) -> list[Action]:
    """The open-loop plan for a subgoal at (distance, relative heading)."""
    n_turn = int(round(abs(wrap_angle(rel_heading)) / turn))
    t = Action.TURN_RIGHT if wrap_angle(rel_heading) > 0 else Action.TURN_LEFT
    return [t] * n_turn + [Action.FORWARD] * int(round(distance / step))


def go_to(env: ContinuousEnv, target_xy: np.ndarray, max_actions: int = 60) -> Approach:
    """Face ``target_xy`` and walk to it; stops early on a collision."""
    pos = env.position
    d = target_xy - pos
    rel = wrap_angle(math.atan2(d[0], d[1]) - env.heading)
    plan = actions_to(rel, float(np.linalg.norm(d)), env.config.turn_angle, env.config.forward_step)[:max_actions]
    moved, collided, trail = 0.0, False, []
    n = 0
    for a in plan:
        n += 1
        if env.step(a):
            collided = True
            break
        if a == Action.FORWARD:
            moved += env.config.forward_step
            trail.append(env.position)
    return Approach(n, moved, collided, trail)
