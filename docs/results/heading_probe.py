"""What does a policy do on flat ground as the heading error changes? Action probabilities, nothing else varied.

Usage: PYTHONPATH=. python docs/results/heading_probe.py AGENT [SEED ...]

For each SEED (default 3 and 4) the rover starts on scene1 (flat ground) in an env with the agent's own camera
(from its config.yaml), drives 6 straight steps to fill the frame stacks, and the policy's action probabilities
are printed with the state's heading error set to −30° … +30° (the frames, scans and the rest of the state kept).
"""
import sys

import numpy as np
import torch as th

from agents.evaluate import _trained_depth, resolve_agent_path
from agents.store import load_policy
from curricula import make_env
from lunar_env.env import ACTIONS


def main(spec, seeds):
    folder = resolve_agent_path(spec)
    depth = _trained_depth(folder, make_env("scene1", mode="physics"))
    overrides = {"depth": {"mount_height_m": depth.mount_height_m, "tilt_deg": depth.tilt_deg,
                           "hfov_deg": depth.hfov_deg}} if depth is not None else None
    env = make_env("scene1", mode="physics", overrides=overrides)
    policy = load_policy(folder, env.observation_space, env.action_space, greedy=True).model.policy
    print("actions (v, ω):", list(ACTIONS))
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        for _ in range(6):
            obs, *_ = env.step(2)
        print(f"{spec}, seed {seed}, state {[round(float(x), 3) for x in obs['state']]}")
        for deg in (-30, -10, -5, -2, 0, 2, 5, 10, 30):
            o = {k: th.as_tensor(np.asarray(v)[None]) for k, v in obs.items()}
            o["state"] = o["state"].clone()
            o["state"][0, 0] = float(np.radians(deg) / np.pi)
            with th.no_grad():
                p = policy.get_distribution(o).distribution.probs[0].numpy()
            print(f"  heading error {deg:+4d}°: most likely {int(p.argmax())}, p = {[round(float(x), 3) for x in p]}")
    env.close()


if __name__ == "__main__":
    main(sys.argv[1], [int(x) for x in sys.argv[2:]] or [3, 4])
