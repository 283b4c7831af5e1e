# High Performance Racing over a week: does what is learnt with assistance remain?
# Day 1: baseline, practice, evaluation; day 2: a warm-up lap, practice, evaluation (the
# immediate post-test); day 7: a retention evaluation with no warm-up (a warm-up lap would be
# practice, and the retention test measures what remains). docs/protocols.md walks through it.
#
# The trials are SHORT ON PURPOSE: 30 s of driving each (the paper's protocol gives 180 s for
# a lap), so that `psnlab simulate --protocol study_protocols/racing_retention.yaml
# --participants 6` runs its 66 trials in a few minutes on 2 cores. A 30 s trial is part of a
# lap, so the lap time counts at the 30 s limit (analysis.gains' unfinished-trial rule) and
# says little; DTW, control jerk and collisions are measured on the part driven. For people,
# raise trial.time_limit_s to 180.
name: High Performance Racing, retention
version: 1
task: racing
conditions: [psn, blended, none]
assignment: {method: permuted_blocks, blocks_of: 2}
show_assistance: false
show_nudge_target: false
texts:
  consent: |
    You are invited to take part in a study of how people learn to drive a race car in a
    simulator, and how much of it they remember. It has **three sessions**: today (about 15
    minutes), tomorrow or the day after (about 15 minutes), and one about a week later (about
    5 minutes). Each time you come back with this same link; it tells you when. We record your
    driving inputs and the car's motion under a pseudonymous code. If you wish, you can leave
    an e-mail address for reminders: it is kept apart from your study data, used only for the
    reminders and deleted when your last session is over. You may stop at any time without
    giving a reason.
  instructions: |
    Drive the circuit as fast as you can. Each trial ends after 30 seconds of driving. Stay on
    the track: touching a barrier counts as a collision and costs time. Some practice laps may
    give you help with the controls.
  debrief: |
    Thank you! This study compares ways of assisting learners, and how much of what they
    learnt remains a week later. Some participants practised with an AI assistant that blends
    its control with theirs, some with one that nudges them towards the states where they learn
    most, and some practised alone.
sessions:
  - name: Day 1
    phases:
      - {name: baseline, trials: 1, assistance: none}
      - {name: practice, trials: 2, assistance: condition}
      - {name: evaluation, trials: 1, assistance: none}
  - name: Day 2
    opens_after_h: 24   # a day after day 1's last trial
    window_h: 48        # open for two days (24-72 h after day 1)
    text: Welcome back for the second session. You start with a warm-up lap that does not count.
    phases:
      - {name: familiarisation, trials: 1, assistance: none}
      - {name: practice, trials: 2, assistance: condition}
      - {name: evaluation, trials: 2, assistance: none}
  - name: Day 7
    opens_after_h: 120  # five days after day 2's last trial: about a week after day 1
    window_h: 48
    text: Welcome back for the last session, a short test of what you remember.
    phases:
      - {name: evaluation, trials: 2, assistance: none}
trial: {time_limit_s: 30, countdown_s: 2, laps: 1, reconnect_grace_s: 20}
assist:
  blended: {alpha: 0.8}
  psn: {alpha: 0.8, w1: 0.5, w2: 0.5, beam: 5, horizon_s: 1.0, replan_s: 0.5, interval_m: 60}
reminders:
  ask_email: true   # the return page offers to e-mail a reminder (optional for the participant)
questionnaire:
  - {id: confidence, type: likert, prompt: "I feel confident driving this track.", scale: 7}
  - {id: remembered, type: likert, prompt: "I remembered how to drive the track.", scale: 7}
  - {id: tlx, type: nasa_tlx}
withdrawal: {data: keep}
