"""Lunar rover simulation: terrain, rover, sensors, reward, env, config.

Importing this package registers the Gymnasium id ``LunarRover-v0``:
``gym.make("LunarRover-v0", stage="scene2", mode="kinematic")``.
"""

from gymnasium.envs.registration import register, registry

if "LunarRover-v0" not in registry:
    register(id="LunarRover-v0", entry_point="lunar_demo.curricula:make_env")
