"""Does the 0.5 m/s half of Table 1 matter? local-seen on its camera, as it is and never slowing down.

Usage: PYTHONPATH=. python docs/results/seen_planner_never_slow.py OUT.json '{"depth": {"mount_height_m": 1.0, "tilt_deg": 35}}' [EPISODES]

A learned agent's shadow trace (docs/results/failure_diag.py) showed it drives at 1 m/s on 99.7 % of the steps
of its successful episodes and 96 % of its failed ones, while the planner on the same frames slows to 0.5 m/s
(half the turn radius) when the way ahead is blocked within 1.5 m or it turns hard. This runs the 4-frame planner
with and without that, on the tasks of `lunar-demo compare --stage scene2 --episodes N --seed 5000`.
"""
import json
import sys

from agents.baselines import SeenLocalPlannerAgent
from curricula import make_env
from seen_planner_cameras import run_and_save  # this folder is the script's sys.path[0]


class NeverSlow:
    """An agent with each 0.5 m/s action replaced by the 1 m/s one of the same turn rate (Table 1: k → k − 5)."""

    def __init__(self, inner):
        self.inner, self.name = inner, inner.name + "-never-slow"

    def reset(self, env, seed=None):
        self.inner.reset(env, seed)

    def act(self, obs, env):
        a = self.inner.act(obs, env)
        return a - 5 if a >= 5 else a


if __name__ == "__main__":
    out = sys.argv[1]
    overrides = json.loads(sys.argv[2]) if len(sys.argv) > 2 else {}
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 100
    env = make_env("scene2", mode="physics", overrides=overrides or None)
    agents = {"seen4": SeenLocalPlannerAgent(), "seen4_never_slow": NeverSlow(SeenLocalPlannerAgent())}
    run_and_save(env, agents, n, overrides, out)
