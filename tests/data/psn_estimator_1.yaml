# A short PSN study on racing estimator version 1 (a lab's own, trained by `psnlab zpd train`):
# its creation fails unless that version is stored; every trial records its hash.
name: PSN on estimator version 1
task: racing
conditions: [psn]
texts: {consent: Test consent text., instructions: Test instructions.}
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 2, assistance: condition}
  - {name: evaluation, trials: 1, assistance: none}
trial: {time_limit_s: 10, countdown_s: 1, reconnect_grace_s: 20}
assist:
  psn: {alpha: 0.8, estimator: "1"}
