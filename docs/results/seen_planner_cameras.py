"""local-seen on the 100 scene2 tasks (seed 5000) with a camera override; per-task terminations.

Usage: python docs/results/seen_planner_cameras.py OUT.json '{"depth": {"mount_height_m": 1.0, "tilt_deg": 35}}' 4,0 [--local]
(the memory steps K of each local-seen:K to run; --local adds the privileged planner).
The same tasks as `lunar-demo compare --stage scene2 --episodes 100 --seed 5000 --set ...`."""
import json, sys, time
from lunar_demo.curricula import make_env
from lunar_demo.agents.baselines import LocalPlannerAgent, SeenLocalPlannerAgent
from lunar_demo.agents.evaluate import run_tasks

def run_and_save(env, agents, n, overrides, out):
    """The agents on the n scene2 tasks of seed 5000; per-task terminations to ``out`` (JSON), success printed."""
    t = time.time()
    recs = run_tasks(env, agents, n, seed=5000, episodes_per_map=4)
    res = {"overrides": overrides, "seconds": time.time() - t, "agents": {}}
    for label, rs in recs.items():
        terms = [r["termination"] for r in rs]
        res["agents"][label] = {"success": sum(t == "goal" for t in terms) / n, "terminations": terms}
        print(label, res["agents"][label]["success"], {k: terms.count(k) for k in set(terms)}, flush=True)
    json.dump(res, open(out, "w"), indent=1)


if __name__ == "__main__":
    out = sys.argv[1]
    overrides = json.loads(sys.argv[2]) if len(sys.argv) > 2 else {}
    mems = [int(m) for m in sys.argv[3].split(",")] if len(sys.argv) > 3 else [4, 1, 0]
    with_local = "--local" in sys.argv
    n = 100
    env = make_env("scene2", mode="physics", overrides=overrides or None)
    agents = {"local": LocalPlannerAgent()} if with_local else {}
    for m in mems:
        agents[f"seen{m}"] = SeenLocalPlannerAgent(memory_steps=m)
    run_and_save(env, agents, n, overrides, out)
