# A shortened racing protocol for the bot tests: one 8-second trial per phase, two conditions.
name: Bots racing test
task: racing
conditions: [none, blended]
assignment: {method: permuted_blocks, blocks_of: 1}
show_assistance: false
texts:
  consent: Test consent text.
  instructions: Test instructions.
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 1, assistance: condition}
  - {name: evaluation, trials: 1, assistance: none}
trial: {time_limit_s: 8, countdown_s: 1, reconnect_grace_s: 20}
assist:
  blended: {alpha: 0.8}
questionnaire:
  - {id: confidence, type: likert, prompt: "I feel confident.", scale: 7}
  - {id: learned, type: text, prompt: "What did you learn?"}
