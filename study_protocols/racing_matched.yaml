# High Performance Racing (paper, Section 5.1) with a matched-assistance control arm: 2 baseline,
# 2 practice, 2 evaluation trials. blended_matched is blended assistance (Eq. 1) whose alpha is
# redrawn every replan_s (0.5 s) from alpha_samples, PSN's alpha' distribution, whatever the
# state: a PSN-vs-blended difference that is only PSN's lower alpha' shows up against it too
# (docs/psn.md, "Matched assistance"). The paper has no such arm.
name: High Performance Racing, matched assistance
version: 1
task: racing
conditions: [psn, blended, blended_matched, none]
assignment: {method: permuted_blocks, blocks_of: 2}
show_assistance: false
show_nudge_target: false
texts:
  consent: |
    You are invited to take part in a study of how people learn to drive a race car in a
    simulator. You will drive about 6 laps with the keyboard, a gamepad or a steering wheel, and
    answer a few questions. It takes about 30 minutes. We record your driving inputs and the car's
    motion under a pseudonymous code; no name or contact detail is stored. You may stop at any
    time without giving a reason.
  instructions: |
    Drive one lap of the circuit as fast as you can. Each trial ends when you cross the finish
    line or after 3 minutes. Stay on the track: touching a barrier counts as a collision and costs
    time. Some practice laps may give you help with the controls.
  debrief: |
    Thank you! This study compares ways of assisting learners. Some participants practised with
    an AI assistant that blends its control with theirs (at a fixed or a varying share), some
    with one that nudges them towards the states where they learn most, and some practised alone.
phases:
  - {name: baseline, trials: 2, assistance: none}
  - {name: practice, trials: 2, assistance: condition}
  - {name: evaluation, trials: 2, assistance: none}
trial: {time_limit_s: 180, countdown_s: 3, laps: 1, reconnect_grace_s: 20}
assist:
  blended: {alpha: 0.8}
  psn: {alpha: 0.8, w1: 0.5, w2: 0.5, beam: 5, horizon_s: 1.0, replan_s: 0.5, interval_m: 60}
  blended_matched:
    replan_s: 0.5  # a new alpha every 0.5 s of the trial's clock, as often as PSN searches
    # PSN's alpha' = 0.8 (1 - phi(s)), measured offline before any pilot: 8 fresh simulated
    # novices (server/learners/driver.py, seeds 0-7) each drove one lap under assist.psn above
    # with the shipped racing estimator (version 0), and every tick's applied alpha' was pooled
    # (69,292 ticks, mean 0.457); these are its 21 quantiles at 0, 0.05, ..., 1, rounded to 3
    # decimals (scripts/matched_alpha_offline.py prints them). Replace them with your pilot's:
    # psnlab matched-alpha --study N
    alpha_samples: [0.0, 0.086, 0.202, 0.276, 0.326, 0.353, 0.368, 0.382, 0.397, 0.409, 0.442,
                    0.486, 0.524, 0.546, 0.57, 0.599, 0.637, 0.671, 0.718, 0.743, 0.8]
questionnaire:
  - {id: confidence, type: likert, prompt: "I feel confident driving this track.", scale: 7}
  - {id: assist_helpful, type: likert, prompt: "The practice laps helped me improve.", scale: 7}
  - {id: learned, type: text, prompt: "What did you learn during the practice laps?"}
  - {id: tlx, type: nasa_tlx}  # raw NASA-TLX: six scales, 0-100 (docs/protocols.md)
withdrawal: {data: keep}  # "Withdraw from the study" keeps what was recorded (or: delete)
