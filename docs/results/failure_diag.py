"""Why does a learned agent fail where a planner on the same frames does not? A per-step shadow trace.

Usage: PYTHONPATH=. python docs/results/failure_diag.py AGENT OUT.json [EPISODES] [SEED] [STAGE] [FIRST]

The agent drives the tasks of ``lunar-demo compare --stage STAGE --episodes N --seed S`` (STAGE scene2 unless
given; FIRST > 0 starts at that task, so two processes can split one run; physics,
4 tasks per map) in an env with the agent's own camera (from its config.yaml), greedy. At every step two
planners that do not act are asked what they would do from the rover's state: ``local-seen`` (it knows the
true slope of the cells the last 4 depth frames and lidar scans returned) and ``local`` (the true map 3 m
ahead). The trace keeps, per step, the policy's action, the rover's pitch and roll, and for each planner
whether the corridor straight ahead was blocked (over 15°) and which way it would turn.

For each failed episode it reports the warning the sensors gave: how many steps before the end the seen
planner first read the way straight ahead as blocked (continuously up to the end), the same for the true map,
and whether the policy turned the way the seen planner would have in the steps it was warned.
"""
import json
import sys
import time

import numpy as np

from agents.baselines import LocalPlannerAgent, SeenLocalPlannerAgent
from agents.evaluate import EVAL_MAP_SEED_BASE, _trained_depth, make_agent
from agents.stratify import task_stratum
from curricula import make_env
from lunar_env.env import ACTIONS


def lead(flags):
    """Steps before the end that ``flags`` has been true without a break (0: not at the last step)."""
    n = 0
    for f in reversed(flags):
        if not f:
            break
        n += 1
    return n


def streaks(flags):
    """Lengths of the runs of true values in ``flags``."""
    out, n = [], 0
    for f in list(flags) + [False]:
        if f:
            n += 1
        elif n:
            out.append(n)
            n = 0
    return out


def contrast(eps):
    """Successful against failed episodes: how often the seen planner read the way ahead as blocked, the
    longest such run per episode, and what the policy did on those steps."""
    out = {}
    for name, group in (("success", [e for e in eps if e["termination"] == "goal"]),
                        ("failure", [e for e in eps if e["termination"] != "goal"])):
        steps = [x for e in group for x in e["steps"]]
        blocked = [x for x in steps if x["seen_blocked"]]
        out[name] = {
            "episodes": len(group),
            "blocked_share_of_steps": len(blocked) / max(len(steps), 1),
            "longest_blocked_run_median": float(np.median([max(streaks(x["seen_blocked"] for x in e["steps"]) or [0])
                                                           for e in group])) if group else None,
            "slow_share_of_steps": float(np.mean([x["a_v"] < 1 for x in steps])) if steps else None,
            "when_blocked_turned_as_seen_planner": float(np.mean([x["a_turn"] == x["seen_turn"] for x in blocked]))
            if blocked else None,
            "when_blocked_drove_straight": float(np.mean([x["a_turn"] == 0 for x in blocked])) if blocked else None,
        }
        for side, sign in (("left", 1.0), ("right", -1.0)):  # the seen planner's side (+ = left)
            wanted = [x for x in blocked if x["seen_turn"] == sign]
            out[name][f"when_blocked_planner_turned_{side}"] = {
                "steps": len(wanted),
                "policy_turned_that_way": float(np.mean([x["a_turn"] == sign for x in wanted])) if wanted else None,
                "policy_hard_turn_that_way": float(np.mean([x["a_turn"] == sign and x["a_hard"] for x in wanted]))
                if wanted else None}
    return out


def episode(env, agent, seen, local, seed, map_seed):
    obs, info = env.reset(seed=seed, options={"map_seed": map_seed})
    stratum, corridor = task_stratum(env)
    agent.reset(env, seed)
    seen.reset(env, seed)
    local.reset(env, seed)
    steps = []
    while True:
        ds, dl = seen.decide(env), local.decide(env)
        a = agent.act(obs, env)
        ahead = int(np.argmin(np.abs(ds.offsets_rad)))
        st = env.state_rover
        steps.append({
            "a_turn": float(np.sign(ACTIONS[a][1])), "a_v": ACTIONS[a][0], "a_hard": abs(ACTIONS[a][1]) == 1.0,
            "seen_turn": float(np.sign(ACTIONS[ds.action][1])), "seen_blocked": bool(ds.max_slope_deg[ahead] > 15.0),
            "seen_feasible": ds.feasible,
            "true_turn": float(np.sign(ACTIONS[dl.action][1])), "true_blocked": bool(dl.max_slope_deg[ahead] > 15.0),
            "pitch": float(st.pitch_deg), "roll": float(st.roll_deg),
        })
        obs, r, term, trunc, info = env.step(a)
        if term or trunc:
            break
    return {"seed": seed, "map_seed": map_seed, "stratum": stratum, "corridor_max_slope_deg": corridor,
            "termination": info.get("termination"), "steps": steps}


def main():
    spec, out = sys.argv[1], sys.argv[2]
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 100
    seed = int(sys.argv[4]) if len(sys.argv) > 4 else 5000
    stage = sys.argv[5] if len(sys.argv) > 5 else "scene2"
    first = int(sys.argv[6]) if len(sys.argv) > 6 else 0  # tasks first .. first + n - 1 (split a run over processes)
    from agents.evaluate import resolve_agent_path

    folder = resolve_agent_path(spec)
    probe = make_env(stage, mode="physics")
    depth = _trained_depth(folder, probe)
    overrides = {}
    if depth is not None:
        overrides = {"depth": {"mount_height_m": depth.mount_height_m, "tilt_deg": depth.tilt_deg,
                               "hfov_deg": depth.hfov_deg}}
    env = make_env(stage, mode="physics", overrides=overrides or None)
    agent = make_agent(spec, env, 0, greedy=True)
    seen, local = SeenLocalPlannerAgent(), LocalPlannerAgent()
    eps, t = [], time.time()
    for k in range(first, first + n):
        eps.append(episode(env, agent, seen, local, seed + k, EVAL_MAP_SEED_BASE + seed + k // 4))
        e = eps[-1]
        print(k, e["stratum"], e["termination"], len(e["steps"]), flush=True)
    summary = []
    for k, e in enumerate(eps, start=first):
        if e["termination"] == "goal":
            continue
        s = e["steps"]
        ls, lt = lead([x["seen_blocked"] for x in s]), lead([x["true_blocked"] for x in s])
        warned = s[len(s) - ls:] if ls else []
        agree = [x["a_turn"] == x["seen_turn"] for x in warned]
        straight = [x["a_turn"] == 0 for x in warned]
        summary.append({"task": k, "termination": e["termination"], "stratum": e["stratum"],
                        "steps": len(s), "seen_warning_steps": ls, "true_warning_steps": lt,
                        "seen_feasible_at_warning": bool(warned[0]["seen_feasible"]) if warned else None,
                        "turned_as_seen_planner": float(np.mean(agree)) if agree else None,
                        "drove_straight_when_warned": float(np.mean(straight)) if straight else None,
                        "pitch_last": s[-1]["pitch"], "roll_last": s[-1]["roll"]})
        w = s[len(s) - ls] if ls else None
        summary[-1].update(pitch_at_warning=w["pitch"] if w else None, roll_at_warning=w["roll"] if w else None)
    json.dump({"agent": spec, "stage": stage, "first_task": first, "overrides": overrides, "episodes": n, "seed": seed, "seconds": time.time() - t,
               "terminations": [e["termination"] for e in eps], "strata": [e["stratum"] for e in eps],
               "failures": summary, "contrast": contrast(eps), "traces": eps}, open(out, "w"))
    for row in summary:
        print(row)


if __name__ == "__main__":
    main()
