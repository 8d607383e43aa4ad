# The four controllers (docs/model.md §4). Gains act on the position error in sensor volts.
# These defaults are the STUDY'S PLAIN LAWS: no output limit beyond the valve clamp, no
# anti-windup, unfiltered derivative on the error, exact sgn in the friction compensator.
controllers:
  default: tnpid+fss            # controller the daemon starts with
  pid:
    kp: 10.0
    ki: 0.1925
    kd: 0.35
  tnpid:                        # K_P(e) = 1 + f[1 - sech(g e_c)], e_c clipped at e_max_p, ...
    f: 1.65
    g: 30.1
    e_max_p: 0.095
    p: 34.0                     # K_I(e) = 1 / (p + q[1 - sech(r e_c)])
    q: 24.0
    r: 10.0
    e_max_i: 0.35
    a: 1.9                      # K_D(e) = 1 + a[1 - sech(b e_c)]
    b: 1.75
    e_max_d: 0.25
  options:                      # what a real loop adds; these values reproduce the study
    output_limit_v: null        # V around the null; null = the valve clamp is the only limit
    anti_windup: none           # none | clamping | back_calculation (needs output_limit_v)
    back_calculation_gain: 1.0  # 1/s, tracking gain for back_calculation
    derivative_filter_hz: null  # Hz, first-order filter on D; null = unfiltered (study)
    derivative_on: error        # error (study) | measurement
  fss:                          # the +Fss friction compensator
    velocity_filter_hz: 20.0    # Hz, cutoff of the filtered derivative giving v_hat
    sign_width_mm_s: 0.0        # mm/s, tanh(v/width) smooth sign; 0 = exact sgn (study)
  # Per-plant overrides: controllers_for(plant) uses the defaults above with each subsection given
  # here (pid, tnpid, options, fss) replacing the default one whole. Keys: identified | pneumatic
  # | rig. The study's gains are for its identified model; on the pneumatic physics sim they hunt
  # in a ±0.5 mm stick-slip limit cycle, so that plant gets its own PID gains: the output of the
  # `rigd tune --controller all --plant pneumatic ...` command in docs/tuning.md ("Tuned for all
  # four laws"; its overlay docs/figures/tune-pneumatic-all/tuned.yaml), which replaced the
  # hand-run grid's kp 60, ki 0.5, kd 6 (better on held-out references for all four laws). The
  # T-NPID shape constants, options and compensator stay the study's. `rigd identify plant`
  # holds the piston with identify.plant.hold_gains, not with these.
  by_plant:
    pneumatic:
      pid:
        kp: 50.01627492639214   # V/V
        ki: 0.3718178322139475  # V/(V·s)
        kd: 4.905592230570795   # V·s/V
