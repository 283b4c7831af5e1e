"""LunarLander simulated-student study (the paper's Section 4): Double-DQN students under
no assistance, blended, Bragg & Brunskill Q-bumpers, Reddy et al. 2018 and PSN."""
