"""Simulated learners: synthetic drivers (bots) and Double-DQN students for LunarLander."""
