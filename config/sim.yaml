# The simulated rig.
sim:
  plant: pneumatic              # pneumatic (physics model, below) | identified (docs/model.md §2 model)
  initial_position_mm: 0.0      # mm, where the simulated piston starts
  identified:                   # identified model (docs/model.md §2), best fit 91.99 %
    a: [[-0.2921, -0.02056, -0.000085],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0]]
    b: [1.0, 0.0, 0.0]
    c: [0.03468, 0.1468, -0.002041]
    d: 0.0
    friction_feedback: true     # plant input is u + Kf*Fss(v)
  # Physics model of the rig (hal/sim/pneumatic.py). The study gives none of these numbers:
  # every value is an ASSUMED DEFAULT for the LS-V15s valve on the ACTB-200 cylinder, to be
  # replaced by measured values (rigd identify fits friction and the plant on the real rig).
  pneumatic:
    bore_mm: 38.1               # mm, piston diameter, 1.5 in (assumed default)
    rod_mm: 15.875              # mm, rod diameter, 5/8 in, on the B side (assumed default)
    dead_volume_a_cm3: 10.0     # cm³, chamber A at position 0: port and hose (assumed default)
    dead_volume_b_cm3: 10.0     # cm³, chamber B at full stroke (assumed default)
    moving_mass_kg: 2.0         # kg, piston + rod + carriage (assumed default, 1-5 kg)
    external_force_n: 0.0       # N, constant load along +position; 0 = horizontal, unloaded
    supply_kpa: 600.0           # kPa gauge, 6 bar supply (assumed default)
    atmosphere_kpa: 101.325     # kPa absolute, ambient and exhaust (assumed default)
    temperature_k: 293.15       # K, supply and chamber air, isothermal walls (assumed default)
    polytropic_n: 1.2           # 1 = isothermal .. 1.4 = adiabatic (assumed default)
    valve_c_dm3_s_bar: 0.5      # dm³/(s·bar), ISO 6358 sonic conductance per edge, fully open (assumed default)
    valve_b: 0.3                # ISO 6358 critical pressure ratio (assumed default)
    laminar_ratio: 0.999        # above this p_down/p_up the flow is linear in Δp (numerical, assumed default)
    spool_bandwidth_hz: 80.0    # Hz, first-order spool lag (assumed default)
    overlap: 0.02               # fraction of spool travel = 0.1 V dead band around the null (assumed default)
    leakage: 0.002              # every edge's conductance when closed, fraction of C (assumed default)
    limit_min_mm: null          # mm, low limit switch made at or below; null = none fitted
    limit_max_mm: 303.8         # mm, the safety limit switch (Tezuo AZ8104), 1 mm before the stop (assumed default)
    substeps: 10                # integration sub-steps per control tick (0.1 ms at 1 kHz); see docs/plants.md
    true_null_v: null           # V, the command at which the simulated spool is centred (a real valve's
                                # null is its own, apart from rig.valve.null_v; rigd calibrate null
                                # finds it); null = exactly at rig.valve.null_v
  sensors:
    position_sensor: analog     # analog (30.48 mm/V through the ADC) | encoder (quadrature counts)
    encoder_counts_per_mm: 100.0  # counts/mm after x4 decoding, encoder mode only (assumed default)
    position_noise_v: 0.0       # V, std of position-signal noise (seeded)
    pressure_noise_v: 0.0       # V, std of pressure-signal noise
    adc_bits: 16                # PCI-6221: 16-bit AI; 0 = no quantisation
    adc_min_v: -10.0
    adc_max_v: 10.0
    seed: 0
  overrun:                      # the simulator's overrun rules: its plant advances one period per
    max_consecutive: null       # tick, so a late tick slows the simulation instead of blinding the
    budget_count: null          # controller; status counts late ticks (timing.late_ticks). Set
    budget_window_s: 10.0       # these as in daemon.overrun to fault on them anyway.
    max_stall_s: null
  watchdog_ms: 500.0            # ms, the simulated rig's watchdog (daemon.watchdog_ms is the rig's):
                                # longer, as a simulated rig usually runs without real-time
                                # scheduling on a shared machine, where 20 ms pauses are ordinary
  charge_pump_hold_ms: 5.0      # ms, the simulated monostable on the enable line: the valve loses
                                # power this long after the core's last pulse (docs/real-rig.md)
