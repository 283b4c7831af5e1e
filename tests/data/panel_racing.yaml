# A short protocol recruited through Prolific's open link, with NASA-TLX and withdrawal (keep):
# tests/browser/test_panel_and_withdrawal.py, tests/integration/test_recruitment.py.
name: Panel racing test
task: racing
conditions: [none]
texts:
  consent: Test consent text. You may stop at any time.
  instructions: Test instructions.
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 1, assistance: condition}
trial: {time_limit_s: 6, countdown_s: 1, reconnect_grace_s: 20}
questionnaire:
  - {id: tlx, type: nasa_tlx}
  - {id: fun, type: likert, prompt: "Driving was fun.", scale: 5, required: false}
recruitment:
  panel: prolific
  completion_url: "https://app.prolific.com/submissions/complete?cc=C1TEST&code={completion_code}"
  screen_out_url: "https://app.prolific.com/submissions/complete?cc=SCREENED"
  return_url: "https://app.prolific.com/submissions/complete?cc=RETURNED"
  redirect_after_s: 2
withdrawal: {data: keep}
