# Calibration data for the phi_zpd estimators (paper, Sections 5.1, 5.2): novices drive assisted
# (alpha = 0.8) and unassisted trials in random order. The paper used 50 racing demonstrations,
# and 17 drivers x 4 trials x 8 spots for parking (zpd_calibration_parking.yaml).
# Then: psnlab zpd train --study ID --task racing (stores the next version, with its quality
# report), and name that version in the PSN study's protocol: assist: {psn: {estimator: "N"}}
# (docs/psn.md, "From calibration to a PSN study").
name: Learnability calibration (racing)
version: 1
task: racing
conditions: [blended]
texts:
  consent: |
    You are invited to help calibrate a driving simulator. You will drive 4 laps, some with help
    from an assistant. We record your driving inputs and the car's motion under a pseudonymous
    code; no name or contact detail is stored. You may stop at any time.
  instructions: |
    Drive each lap as fast as you can while staying on the track.
phases:
  - {name: calibration, trials: 4, mix: {blended: 2, none: 2}}
trial: {time_limit_s: 180, countdown_s: 3, laps: 1}
assist:
  blended: {alpha: 0.8}
questionnaire: []
