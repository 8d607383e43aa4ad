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
  # in a ±0.5 mm stick-slip limit cycle, so that plant gets its own PID gains (tuned by a grid
  # over kp, ki, kd and the derivative filter on three steps; see docs/tuning.md). `rigd tune
  # --controller pid` found gains with a better held-out IAE but a worse hold and, with the T-NPID
  # laws, a failed Popov check. `rigd tune --controller all` with the hold and the slow ramp as
  # constraints found kp 50.02, ki 0.372, kd 4.91, better on the held-out references for each law
  # (docs/tuning.md, "Tuned for all four laws", the command and its overlay); not adopted yet
  # because rigd identify plant's acceptance was measured with these gains and must be re-derived.
  # The T-NPID shape constants, options and compensator stay the study's.
  by_plant:
    pneumatic:
      pid:
        kp: 60.0                # V/V
        ki: 0.5                 # V/(V·s)
        kd: 6.0                 # V·s/V
