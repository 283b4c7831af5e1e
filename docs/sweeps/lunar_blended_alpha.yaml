# Blended assistance's alpha for LunarLander students (docs/simulated_studies.md):
#   psnlab sweep --grid docs/sweeps/lunar_blended_alpha.yaml --out docs/sweeps/lunar_blended_alpha
study: lunar
seeds: 5
episodes: 300
grid:
  method: [blended]
  alpha: [0.1, 0.3, 0.5, 0.8]
