# Two 4-second trials, for the tests of a trial's end while the database cannot write.
name: Outage racing test
task: racing
conditions: [none]
texts: {consent: c, instructions: i}
phases: [{name: baseline, trials: 2, assistance: none}]
trial: {time_limit_s: 4, countdown_s: 0.5, reconnect_grace_s: 20}
