"""How does each agent steer on the way to its goal? Action shares and steering reversals, greedy.

Usage: PYTHONPATH=. python docs/results/gait_probe.py OUT.json EPISODES SEED STAGE AGENT [AGENT ...]

Each agent drives the tasks of ``lunar-demo compare --stage STAGE --episodes N --seed S`` (physics,
4 tasks per map, held-out map seeds) greedily, as ``make_agent`` builds it for ``compare`` (a trained
agent with its own camera sees its own frames). Per agent it reports the share of steps on each
Table-1 action, the share driven straight (ω = 0), the steering reversals per 100 steps (a turn whose
sign differs from the last non-zero turn), success, and the measured slip angle over all steps.
"""
import json
import sys
import time

import numpy as np

from agents.evaluate import EVAL_MAP_SEED_BASE, make_agent
from curricula import make_env
from lunar_env.env import ACTIONS


def drive(env, agent, seed, map_seed):
    obs, info = env.reset(seed=seed, options={"map_seed": map_seed})
    agent.reset(env, seed)
    acts, slip_angle = [], []
    while True:
        a = int(agent.act(obs, env))
        acts.append(a)
        obs, _, term, trunc, info = env.step(a)
        slip_angle.append(abs(float(info.get("slip_angle_measured_deg", np.nan))))
        if term or trunc:
            return acts, bool(info.get("is_success")), slip_angle


def main(out, episodes, seed, stage, agents):
    env = make_env(stage, mode="physics")
    res = {"stage": stage, "episodes": episodes, "seed": seed, "agents": {}}
    for name in agents:
        t0 = time.perf_counter()
        counts, rev, steps, succ, slips = np.zeros(len(ACTIONS), int), 0, 0, 0, []
        for k in range(episodes):
            agent = make_agent(name, env, seed=seed + k, greedy=True)
            acts, ok, sa = drive(env, agent, seed + k, EVAL_MAP_SEED_BASE + seed + k // 4)
            succ += ok
            slips += sa
            last = 0.0
            for a in acts:
                w = ACTIONS[a][1]
                rev += w * last < 0
                last = w or last
                counts[a] += 1
            steps += len(acts)
        straight = sum(int(counts[i]) for i, (_, w) in enumerate(ACTIONS) if w == 0)
        row = {"steps": steps, "success": succ / episodes, "straight_share": straight / steps,
               "reversals_per_100_steps": 100 * rev / steps, "action_share": (counts / steps).round(4).tolist(),
               "slip_angle_measured_deg": float(np.nanmean(slips)) if slips else None,
               "wall_s": time.perf_counter() - t0}
        res["agents"][name] = row
        print(f"{name}: success {100 * row['success']:.0f} %, straight {100 * row['straight_share']:.0f} % of "
              f"{steps} steps, {row['reversals_per_100_steps']:.1f} reversals per 100 steps, slip angle "
              f"{row['slip_angle_measured_deg']:.2f}°", flush=True)
    env.close()
    with open(out, "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5:])
