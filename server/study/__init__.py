"""The study engine: protocols as data, condition assignment, the participant's way through a
study, and the trial runner that ticks a simulation under the assigned assistance."""
