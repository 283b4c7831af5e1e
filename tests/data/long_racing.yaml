# One 20-second trial, for the database outage test.
name: Long racing test
task: racing
conditions: [none]
texts: {consent: c, instructions: i}
phases: [{name: baseline, trials: 1, assistance: none}]
trial: {time_limit_s: 20, countdown_s: 1}
