# One 30-second trial: long enough that another host restarts while it runs.
name: Two hosts test
task: racing
conditions: [none]
texts: {consent: c, instructions: i}
phases: [{name: baseline, trials: 1, assistance: none}]
trial: {time_limit_s: 30, countdown_s: 1, reconnect_grace_s: 20}
