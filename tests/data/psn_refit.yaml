# PSN on racing estimator version 1, refitted for each participant after every 2 of their
# completed trials (Algorithm 1's UpdateZPD during a study).
name: PSN with refits
task: racing
conditions: [psn]
texts: {consent: Test consent text., instructions: Test instructions.}
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 3, assistance: condition}
trial: {time_limit_s: 10, countdown_s: 1, reconnect_grace_s: 20}
assist:
  psn: {alpha: 0.8, estimator: "1"}
zpd_refit: {every_trials: 2, prior_weight: 300}
