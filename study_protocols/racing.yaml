# High Performance Racing (paper, Section 5.1): 2 baseline, 2 practice, 2 evaluation trials.
name: High Performance Racing
version: 1
task: racing
conditions: [psn, blended, none]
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
    an AI assistant that blends its control with theirs, some with one that nudges them towards
    the states where they learn most, and some practised alone.
phases:
  - {name: baseline, trials: 2, assistance: none}
  - {name: practice, trials: 2, assistance: condition}
  - {name: evaluation, trials: 2, assistance: none}
trial: {time_limit_s: 180, countdown_s: 3, laps: 1, reconnect_grace_s: 20}
assist:
  blended: {alpha: 0.8}
  psn: {alpha: 0.8, w1: 0.5, w2: 0.5, beam: 5, horizon_s: 1.0, replan_s: 0.5, interval_m: 60}
questionnaire:
  - {id: confidence, type: likert, prompt: "I feel confident driving this track.", scale: 7}
  - {id: assist_helpful, type: likert, prompt: "The practice laps helped me improve.", scale: 7}
  - {id: learned, type: text, prompt: "What did you learn during the practice laps?"}
  - {id: tlx, type: nasa_tlx}  # raw NASA-TLX: six scales, 0-100 (docs/protocols.md)
withdrawal: {data: keep}  # "Withdraw from the study" keeps what was recorded (or: delete)
# Recruiting through Prolific? One open link for the study (shown on its dashboard page):
# recruitment:
#   panel: prolific
#   completion_url: "https://app.prolific.com/submissions/complete?cc=YOURCODE"
#   screen_out_url: "https://app.prolific.com/submissions/complete?cc=SCREENCODE"
#   return_url: "https://app.prolific.com/submissions/complete?cc=RETURNCODE"
