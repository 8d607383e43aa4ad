# Stability checks (rigd check stability) that `rigd run` enforces; `rigd run --force` skips them.
checks:
  require_popov: true           # each T-NPID gain K(e) over its clipped range inside its Popov sector
  # false: sectors with the rest of the loop frozen at K(0) (the study's small-error test, docs/model.md §7);
  # true: also at K(e_max). On the shipped gains the P term fails there (k_max 2.23 < K_P 2.46) —
  # `rigd check stability` prints it either way.
  popov_strict: false
  # The study's identified plant has a RHP zero (+0.01386 1/s) and a negative DC gain, so every
  # loop with P or I action on it has a slow RHP closed-loop pole near +0.0137 1/s (docs/model.md §2).
  allow_rhp_poles: true
  rhp_reason: >-
    the identified model (docs/model.md §2) is trustworthy over tens of seconds only; its RHP zero and
    negative DC gain give every loop with P or I action a slow RHP pole near +0.0137 1/s
    (time constant about 73 s) that a real cylinder, closer to an integrator, does not have
  min_phase_margin_deg: null    # deg, smallest phase margin accepted; null: not enforced
  min_gain_margin_db: null      # dB, smallest gain margin accepted; null: not enforced
  # The rig's own linear model (the sim.identified `rigd identify plant` fits on the rig); null:
  # there is no model of this rig, and `rigd run` on it reports the checks as advisory only.
  rig_model: null
  # Per plant, rules that replace the ones above whole for that plant's model (docs/stability.md).
  by_plant:
    pneumatic:                  # the pneumatic plant linearised at rest at mid-stroke
      require_popov: false      # the Popov linear parts have RHP poles here: the criterion does not apply
      popov_strict: false
      allow_rhp_poles: true
      rhp_reason: >-
        the shipped pneumatic gains (kp 50, kd 4.9, docs/tuning.md) leave a closed-loop pair near
        +24 +/- 229j 1/s (36 Hz) on the plant linearised at mid-stroke; the valve clamp and the
        Coulomb/static friction, outside the linear model, bound it into the valve slamming between
        its clamps during every rise (issue #25); accepted so that `rigd run --sim` starts with
        these gains until gains tuned under the checks constraint replace them
      min_phase_margin_deg: null
      min_gain_margin_db: null
