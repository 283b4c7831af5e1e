# The hidden-and-frozen tab test: two 10-second trials (a hidden hold, its countdown, a 3 s
# hang, its hold and countdown must fit in the first, on a loaded machine too) and a questionnaire.
name: Holds racing test
task: racing
conditions: [psn]  # the practice trial runs the costliest policy
show_assistance: true
texts:
  consent: Test consent text.
  instructions: Test instructions.
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 1, assistance: condition}
trial: {time_limit_s: 10, countdown_s: 1, reconnect_grace_s: 20}
questionnaire:
  - {id: confidence, type: likert, prompt: "I feel confident.", scale: 5}
  - {id: learned, type: text, prompt: "What did you learn?"}
