# System identification (docs/model.md §6): `rigd identify friction` and `rigd identify plant`.
identify:
  window_min_mm: 60.0           # mm, safety window: every run stays inside [min, max]; leaving
  window_max_mm: 245.0          # mm   it (or a limit switch) nulls the valve and aborts
  stop_margin_mm: 8.0           # mm, a run ends this far inside the window ...
  stop_time_s: 0.1              # s,  ... plus velocity x this (room to coast to rest at null)
  settle_s: 0.5                 # s, at null before and after each run
  bore_mm: null                 # mm, the RIG's piston bore (the sim uses sim.pneumatic.bore_mm)
  rod_mm: null                  # mm, the RIG's rod diameter, B side (sim: sim.pneumatic.rod_mm)
  move:                         # P law that brings the piston to a run's start
    kp_v_per_mm: 0.05           # V/mm
    min_v: 0.0                  # V, added to |u| while moving (to cross the valve overlap)
    max_v: 1.0                  # V, largest |u| of a move
    tolerance_mm: 2.0           # mm, a move ends within this of its target
    stall_ramp_v_s: 0.5         # V/s, |u| grows at this rate while the piston makes no progress
    timeout_s: 30.0             # s
  friction:
    # |u| (V from the null) of the constant-voltage runs, each run in both directions. Slow
    # runs that stick-slip have no constant-velocity part and are reported, not used.
    voltages_v: [0.15, 0.2, 0.3, 0.5, 0.8, 1.2, 1.8, 2.5]
    run_max_s: 20.0             # s, a run that has not crossed the window ends here
    derivative_window_s: 0.05   # s, Savitzky-Golay (quadratic) velocity from position
    steady_min_s: 0.2           # s, shortest constant-velocity part used
    steady_rel_tol: 0.05        # velocity std and drift within a steady part, / |mean| ...
    steady_abs_tol_mm_s: 0.2    # mm/s ... plus this
    ramps_per_direction: 3      # slow breakaway ramps per direction (Fs)
    ramp_rate_v_s: 0.05         # V/s, slow: the pressure force rises quasi-statically
    ramp_max_v: 2.0             # V, a ramp that has not broken away by here ends
    breakaway_mm: 0.1           # mm, displacement that counts as motion
    loss: soft_l1               # soft_l1 | huber | linear (least_squares loss)
    loss_scale_n: 2.0           # N, residual where the robust loss bends
    vs_min_mm_s: 0.01           # mm/s, bounds of the vs fit
    vs_max_mm_s: 50.0           # mm/s
  plant:
    # closed_loop (default): the piston is held by `controller` (gains: hold_gains below, else
    # controllers.by_plant of the plant) and an excitation is added to the setpoint or the valve command; a step of
    # bandwidth_step_mm first measures the loop's bandwidth (0.35 / rise time), which ends the
    # excitation's band (x band_factor). The fit simulates the loop (model + the same law + the
    # valve clamp): an indirect prediction-error fit, unbiased by the feedback. open_loop: the
    # multi-sine of f_min_hz..f_max_hz, amplitude_v on the valve alone, for a plant that does
    # not drift (the study's identified model); a cylinder drifts to the window edge in seconds.
    mode: closed_loop           # closed_loop | open_loop
    controller: pid             # law that holds the piston (closed loop)
    # The holding law's gains per plant (identified | pneumatic | rig), laid over the controllers'
    # own (subsections pid, tnpid, options, fss, each replacing the controllers' one whole). The
    # record is a measurement procedure: its loop sets the excitation's band and the fit simulates
    # it, so it stays the loop it was validated with when the controllers are retuned. The
    # pneumatic sim keeps the hand-grid PID gains its acceptance (docs/identification.md) was
    # measured with; the controllers' tuned ones make the same record favour order 2.
    hold_gains:
      pneumatic:
        pid: {kp: 60.0, ki: 0.5, kd: 6.0}
    inject: setpoint            # setpoint | valve
    signal: prbs                # prbs | multisine
    amplitude_mm: 50.0          # mm, peak of a setpoint excitation (see docs/identification.md)
    bandwidth_step_mm: 10.0     # mm, the step that measures the loop's bandwidth
    band_factor: 1.0            # the band ends at this x the measured bandwidth
    fit_period_s: 0.005         # s, the model loop's sample period in the fit
    orders: [1, 2, 3]           # model orders compared (sim.identified holds 3 states)
    f_min_hz: 0.05              # Hz, lowest frequency of a multi-sine
    f_max_hz: 2.0               # Hz, open loop: highest frequency
    sines: 20                   # log-spaced frequencies, random phases
    amplitude_v: 3.0            # V, peak of a valve excitation (open loop, or inject: valve)
    duration_s: 120.0           # s, estimation part; the validation part is as long
    hold_s: 0.05                # s, open loop: excitation held (ZOH) this long = the fit's period
    pre_roll_s: 1.0             # s, held at rest before the excitation
    start_mm: null              # mm, start position; null = the window centre
    seed: 1                     # random phases / bits (validation: seed + 1)
    check_from_mm: 0.0          # mm, on the sim: the model's step against the plant's, from ...
    check_to_mm: 100.0          # mm  ... to (docs/model.md §5's rig experiment), with all four laws
    check_duration_s: 10.0      # s
