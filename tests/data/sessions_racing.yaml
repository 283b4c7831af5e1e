# Two short sessions a day apart (tests/integration/test_sessions.py,
# tests/browser/test_sessions_page.py): session 2 opens 24 h after session 1 ends, for 48 h.
name: Sessions racing test
task: racing
conditions: [none]
texts:
  consent: Test consent text.
  instructions: Test instructions.
sessions:
  - name: Day 1
    phases:
      - {name: baseline, trials: 1, assistance: none}
  - name: Day 2
    opens_after_h: 24
    window_h: 48
    text: Welcome back for day 2.
    phases:
      - {name: familiarisation, trials: 1}
      - {name: evaluation, trials: 1, assistance: none}
trial: {time_limit_s: 6, countdown_s: 1, reconnect_grace_s: 20}
reminders: {ask_email: true}
