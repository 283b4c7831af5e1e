# Bots practising parking under blended assistance at a bot time scale (test_bots_study.py).
name: Assisted parking bots
task: parking
conditions: [blended]
texts: {consent: c, instructions: i}
phases:
  - {name: practice, trials: 2, assistance: condition, start: in_distribution}
trial: {time_limit_s: 60, countdown_s: 1}
assist:
  blended: {alpha: 0.8}
