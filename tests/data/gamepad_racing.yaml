# One short trial, for the gamepad / wheel and client-conditions browser tests. The system
# check's thresholds are the defaults but only flag (`allow`): a software renderer is slow.
name: Gamepad test
task: racing
conditions: [none]
texts:
  consent: Test consent text.
  instructions: Test instructions.
phases:
  - {name: baseline, trials: 1, assistance: none}
trial: {time_limit_s: 8, countdown_s: 1, reconnect_grace_s: 20}
system_check: {render_s: 1, below: allow}
