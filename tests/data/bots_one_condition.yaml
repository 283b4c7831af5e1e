# The demo study's design (one condition, PSN) shortened for the bot tests: one 8-second trial
# per phase, so no lap is finished.
name: Bots one-condition test
task: racing
conditions: [psn]
show_assistance: true
texts:
  consent: Test consent text.
  instructions: Test instructions.
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 1, assistance: condition}
  - {name: evaluation, trials: 1, assistance: none}
trial: {time_limit_s: 8, countdown_s: 1, laps: 1, reconnect_grace_s: 20}
questionnaire:
  - {id: fun, type: likert, prompt: "Driving was fun.", scale: 5}
