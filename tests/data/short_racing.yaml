# A short protocol for the test suite: two 6-second trials and a questionnaire.
name: Short racing test
task: racing
conditions: [psn]  # the practice trial runs the costliest policy
show_assistance: true
texts:
  consent: Test consent text.
  instructions: Test instructions.
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 1, assistance: condition}
trial: {time_limit_s: 6, countdown_s: 1, reconnect_grace_s: 20}
questionnaire:
  - {id: confidence, type: likert, prompt: "I feel confident.", scale: 5}
  - {id: learned, type: text, prompt: "What did you learn?"}
