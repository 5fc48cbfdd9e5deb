"""The `local` planner step by step: what it chose and read, and the rover's attitude (session 10).

Usage: python docs/results/local_trace.py STAGE N OUT.json   (env: MODE=kinematic|physics, SLOW=1, SEED=5000)
The same tasks as `lunar-demo compare --stage STAGE --episodes N --seed SEED` (4 per map). Per task it prints the
termination, the largest |pitch| or |roll|, the share of steps with no passable candidate ("infeas"), and for the
last 5 steps: whether the chosen corridor was passable, the max slope read along it, the slope of the cell under
the rover, pitch and roll. SLOW=1 drives every action at 0.5 m/s.
"""
import json, os, sys

import numpy as np

from lunar_demo.agents.baselines import LocalPlannerAgent, local_decision
from lunar_demo.agents.evaluate import EVAL_MAP_SEED_BASE
from lunar_demo.agents.stratify import slope_map
from lunar_demo.curricula import make_env

if __name__ == "__main__":
    stage, n, out_path = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    mode, slow, seed0 = os.environ.get("MODE", "physics"), os.environ.get("SLOW") == "1", int(os.environ.get("SEED", 5000))
    env = make_env(stage, mode=mode)
    agent = LocalPlannerAgent()
    out = []
    for k in range(n):
        env.reset(seed=seed0 + k, options={"map_seed": EVAL_MAP_SEED_BASE + seed0 + k // 4})
        agent.reset(env, seed0 + k)
        u = env.unwrapped
        sm = slope_map(u.hm)
        trace = []
        while True:
            d = local_decision(u, agent.cfg)
            i, j = u.hm.index_of_xy(np.array([u.state_rover.position[0]]), np.array([u.state_rover.position[1]]))
            a = d.action + 5 if slow and d.action < 5 else d.action
            _, _, term, trunc, info = env.step(a)
            trace.append(dict(feasible=d.feasible, corridor_deg=d.corridor_max_deg, cell_deg=float(sm[j[0], i[0]]),
                              pitch=info["pitch_deg"], roll=info["roll_deg"]))
            if term or trunc:
                break
        rec = dict(task=k, termination=info["termination"], steps=len(trace),
                   max_attitude_deg=max(max(abs(t["pitch"]), abs(t["roll"])) for t in trace),
                   infeasible_share=float(np.mean([not t["feasible"] for t in trace])), last=trace[-5:])
        out.append(rec)
        print(k, rec["termination"], f"att {rec['max_attitude_deg']:.1f}", f"infeas {rec['infeasible_share']:.2f}",
              "feasible", [t["feasible"] for t in rec["last"]], "corridor", [round(t["corridor_deg"], 1) for t in rec["last"]],
              "cell", [round(t["cell_deg"], 1) for t in rec["last"]], "pitch", [round(t["pitch"], 1) for t in rec["last"]],
              "roll", [round(t["roll"], 1) for t in rec["last"]], flush=True)
    terms = [r["termination"] for r in out]
    print(stage, mode, "slow" if slow else "", "success", terms.count("goal") / n, {t: terms.count(t) for t in set(terms)})
    json.dump({"stage": stage, "mode": mode, "slow": slow, "seed": seed0, "tasks": out}, open(out_path, "w"), indent=1)
