# Parallel Parking (paper, Section 5.2): 2 baseline, 4 practice, 2 in-distribution and
# 2 out-of-distribution evaluation trials.
name: Parallel Parking
version: 1
task: parking
conditions: [psn, blended, none]
assignment: {method: permuted_blocks, blocks_of: 2}
show_assistance: false
show_nudge_target: false
texts:
  consent: |
    You are invited to take part in a study of how people learn to parallel park in a simulator.
    You will make about 10 parking attempts and answer a few questions; it takes about 30
    minutes. We record your driving inputs and the car's motion under a pseudonymous code; no
    name or contact detail is stored. You may stop at any time without giving a reason.
  instructions: |
    Drive down the street and park in the marked gap between the two parked cars, as quickly as
    you can and without touching them or the curb. Brake to a stop; hold brake to reverse. The
    attempt ends when the car is stopped inside the spot, or after 3 minutes.
  debrief: |
    Thank you! This study compares ways of assisting learners. Some participants practised with
    an AI assistant, some practised alone.
phases:
  - {name: baseline, trials: 2, assistance: none, start: in_distribution}
  - {name: practice, trials: 4, assistance: condition, start: in_distribution}
  - {name: evaluation, trials: 2, assistance: none, start: in_distribution}
  - {name: evaluation_ood, trials: 2, assistance: none, start: out_of_distribution}
trial: {time_limit_s: 180, countdown_s: 3, laps: 1, reconnect_grace_s: 20}
assist:
  blended: {alpha: 0.8}
  psn: {alpha: 0.8, w1: 0.5, w2: 0.5, beam: 8, nmpc_every: 8}
questionnaire:
  - {id: confidence, type: likert, prompt: "I feel confident parallel parking now.", scale: 7}
  - {id: learned, type: text, prompt: "What did you learn during the practice attempts?"}
