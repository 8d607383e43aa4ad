# The twin: the pneumatic model's parameters fitted by `rigd identify physics`
# (docs/identification.md). Command: rigd identify physics --sim --out docs/figures/twin-pneumatic/twin.yaml --figure docs/figures/twin-pneumatic/twin.png --json
# Commit: 1095e86+dirty
# Records: the designed sequence on the sim (25 segments)
# 95 % intervals (low, high); unresolved: the data bound the key only this far:
# ci95: sim.pneumatic.valve_c_dm3_s_bar 0.493728 0.506227 resolved
# ci95: sim.pneumatic.valve_b 0.298097 0.301847 resolved
# ci95: sim.pneumatic.overlap 0.0198773 0.0201273 resolved
# ci95: sim.pneumatic.leakage 0.00196758 0.00199883 resolved
# ci95: sim.pneumatic.moving_mass_kg 1.97639 2.02642 resolved
# ci95: friction.fc_n 25.6869 26.3119 resolved
# ci95: friction.fs_n 34.6802 35.3052 resolved
# ci95: friction.fv_n_s_per_mm 0.0968551 0.103105 resolved
# ci95: friction.vs_mm_s 0.370337 0.439533 resolved
sim:
  pneumatic:
    valve_c_dm3_s_bar: 0.499938
    valve_b: 0.299972
    overlap: 0.0200023
    leakage: 0.00198321
    moving_mass_kg: 2.00125
friction:
  fc_n: 25.9994
  fs_n: 34.9927
  fv_n_s_per_mm: 0.0999801
  vs_mm_s: 0.404379
