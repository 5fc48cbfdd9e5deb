"""Agents: PPO/DQN networks and training, the A* baseline, evaluation."""
