"""Lunar rover simulation: terrain, rover, sensors, reward, env, config."""
