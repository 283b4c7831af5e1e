# A short protocol whose system check screens out what it cannot run: thresholds no headless,
# software-rendering browser meets (its frames are capped at 60 a second).
name: Screening test
task: racing
conditions: [none]
texts:
  consent: Test consent text.
  instructions: Test instructions.
phases:
  - {name: baseline, trials: 1, assistance: none}
trial: {time_limit_s: 6, countdown_s: 1}
system_check: {min_fps: 90, max_rtt_ms: 150, min_width: 800, min_height: 450, render_s: 1.5,
               below: exclude}
exclude_trials_if: {fps_p5_below: 20}
