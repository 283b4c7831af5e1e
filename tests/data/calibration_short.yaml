# A short calibration study for the estimator pipeline's tests: assisted (blended, alpha 0.8)
# and unassisted 12-second trials in random order, as study_protocols/zpd_calibration.yaml.
name: Calibration test (racing)
task: racing
conditions: [blended]
texts: {consent: Test consent text., instructions: Test instructions.}
phases:
  - {name: calibration, trials: 4, mix: {blended: 2, none: 2}}
trial: {time_limit_s: 12, countdown_s: 1, reconnect_grace_s: 20}
assist:
  blended: {alpha: 0.8}
