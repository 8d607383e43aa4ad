# The rig (docs/model.md §1): valve, sensors, stroke and loop rate.
rig:
  loop_rate_hz: 1000.0          # Hz, control loop rate
  stroke_mm: 304.8              # Enfield ACTB-200-S10200, 12 in stroke
  soft_min_mm: 5.0              # setpoints outside [soft_min_mm, soft_max_mm] are refused; keep
  soft_max_mm: 299.8            # them a few mm inside the limit switches: a move's overshoot
                                # must not reach a switch (1.1 mm seen on the pneumatic sim)
  position_fault_margin_mm: 3.0 # a reading beyond [0, stroke] by more than this is a fault
  valve:                        # Enfield LS-V15s, 0-10 V command
    null_v: 5.0                 # closed centre: the piston holds (a decision, docs/model.md §1)
    min_v: 0.0
    max_v: 10.0
    polarity: 1                 # valve_v = null_v + polarity * u
  position:                     # analog position signal, 0-10 V over the stroke
    mm_per_v: 30.48             # 1 V = 30.48 mm
    offset_mm: 0.0
  pressure:                     # Gems 1200SGG, 0-10 V for 0-150 psi gauge
    kpa_per_v: 103.42           # 1 V = 15 psi
    offset_kpa: 0.0
    valid_min_kpa: -50.0        # a reading outside this range is a sensor fault
    valid_max_kpa: 1100.0
  following_error:              # while active, |setpoint - position| beyond static_mm plus the
                                # setpoint's travel over the last window_s seconds, for more than
                                # `ticks` ticks in a row, is a fault (valve to null, latched)
    enabled: true
    # The real rig: the study's identified model is the only measure of it we have, so its
    # limits are the identified plant's (docs/safety.md has the runs they come from).
    static_mm: 5.0              # mm allowed at rest
    window_s: 20.0              # s: a step of D is allowed D for this long (its settling)
    ticks: 100                  # ticks in a row beyond the limit before it is a fault
    identified:                 # the simulated identified plant (slow: pid settles in ~12 s)
      static_mm: 5.0
      window_s: 20.0
      ticks: 100
    pneumatic:                  # the simulated pneumatic plant (settles in under 1 s; its laws
      static_mm: 5.0            # hold up to 2 mm off the setpoint against stiction)
      window_s: 2.0
      ticks: 100
  motion:                       # what a request may ask of the piston; beyond it, refused naming
                                # the limit (a stop is always taken). Derived from the plants with
                                # the valve fully open (docs/rig-config.md#motion-limits has the
                                # runs): a setpoint faster or harder than that cannot be followed.
    # The real rig: the identified model is the only measure of it, so its limits are its.
    max_velocity_mm_s: 53.0     # mm/s, move/ramp speed and a sine's 2πfA; the identified plant at
                                # full valve reaches 53.0 mm/s
    max_acceleration_mm_s2: 20.0  # mm/s², a sine's (2πf)²A; the identified plant's 20.7 mm/s²
    max_step_mm: 150.0          # mm, largest setpoint step (setpoint, move --profile step, a
                                # sine's start): a decision, half the stroke; a step opens the
                                # valve fully, a longer way goes by a profiled move
    creep_velocity_mm_s: 5.0    # mm/s, `rigd reset --off-limit`'s jog off a tripped switch
    identified:                 # the simulated identified plant: the rig's numbers
      max_velocity_mm_s: 53.0
      max_acceleration_mm_s2: 20.0
      max_step_mm: 150.0
      creep_velocity_mm_s: 5.0
    pneumatic:                  # the simulated pneumatic plant at full valve: 504 mm/s retracting
      max_velocity_mm_s: 500.0  # (630 extending), 34,700 mm/s² (10 ms mean; 36,900 retracting)
      max_acceleration_mm_s2: 34000.0
      max_step_mm: 150.0
      creep_velocity_mm_s: 5.0
