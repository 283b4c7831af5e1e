# The demo study that `make run` creates: one short trial per phase, PSN for everyone.
name: Demo (racing)
version: 1
task: racing
conditions: [psn]
show_assistance: true
show_nudge_target: true
texts:
  consent: |
    This is the PSN Lab demo. Nothing you do here is part of a real study; your inputs are
    stored only in this machine's demo database.
  instructions: |
    Drive the circuit with the arrow keys or WASD (or a gamepad). Up / W: throttle, Down / S:
    brake, Left / Right or A / D: steer. The first and last laps are yours alone; in the
    middle one the assistant helps.
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 1, assistance: condition}
  - {name: evaluation, trials: 1, assistance: none}
trial: {time_limit_s: 180, countdown_s: 3, laps: 1}
questionnaire:
  - {id: fun, type: likert, prompt: "Driving the demo was fun.", scale: 5}
  - {id: learned, type: text, prompt: "What did you learn?", required: false}
