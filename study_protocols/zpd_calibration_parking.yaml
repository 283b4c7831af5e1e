# Calibration data for the parking phi_zpd table (paper, Section 5.2): each driver makes 8
# attempts, each from its own cell of the discretised approach region (start: candidates; 18
# cells of 1.5 m x 0.4 m beside the front parked car, drawn per driver), half of them assisted
# (alpha = 0.8) and half alone, in random order. The paper had 17 drivers x 4 trials x 8 spots.
# Then: psnlab zpd train --study ID --task parking (stores the next version, with its quality
# report), and name that version in the PSN study's protocol: assist: {psn: {estimator: "N"}}
# (docs/psn.md, "From calibration to a PSN study").
name: Learnability calibration (parking)
version: 1
task: parking
conditions: [blended]
texts:
  consent: |
    You are invited to help calibrate a driving simulator. You will make 8 parking attempts,
    some with help from an assistant. We record your driving inputs and the car's motion under a
    pseudonymous code; no name or contact detail is stored. You may stop at any time.
  instructions: |
    The car stands beside the gap. Reverse into the marked spot between the two parked cars,
    as quickly as you can and without touching them or the curb. Hold brake to reverse.
phases:
  - {name: calibration, trials: 8, mix: {blended: 4, none: 4}, start: candidates}
trial: {time_limit_s: 60, countdown_s: 3, laps: 1}
assist:
  blended: {alpha: 0.8}
questionnaire: []
