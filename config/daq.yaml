# The NI PCI-6221 channel map of the real rig (docs/model.md §1). Used by `rigd run` without --sim and by
# `rigd hal check`; the simulator ignores it. Scaling to mm and kPa is in rig.yaml.
daq:
  device: Dev1                  # NI-DAQmx device name (NI MAX / `rigd hal check` lists them)
  product: PCI-6221             # PCI-6221 (68-pin) | "PCI-6221 (37-pin)": which pinout the
                                #   digital lines and the encoder's PFI inputs are checked against
  pacing: hardware              # hardware: AI sample clock at rig.loop_rate_hz, AO on that clock,
                                #   DAQmxWaitForNextSampleClock; software: on demand, wall clock
  io_timeout_s: 0.05            # s, longest a read, write or clock wait may block before a fault
  report_missed_samples: true   # RealTime.ReportMissedSamp: DAQmx reports a missed sample clock
  late_errors_to_warnings: true # RealTime.ConvLateErrorsToWarnings: being late is counted as an
                                #   overrun by the loop, not a driver error that stops the task
  wait_mode: interrupt          # RealTime.WaitForNextSampClkWaitMode: interrupt (CPU-efficient)
                                #   | poll (lowest wake-up latency; burns its CPU: isolate one)
  ai_convert_rate_hz: 100000.0  # Hz, AI convert clock: a sample's channels are converted within
                                #   n / rate after the clock edge (3 x 10 us), not over the period
  valve_enable_line: null       # DO line (e.g. Dev1/port0/line1), high = valve enabled: raised
                                #   after the loop's first good tick, dropped on every fault, stop
                                #   and exit; see docs/real-rig.md for the wiring. On the card
                                #   `rigd run`, `identify` and `hal check --allow-motion|--clocked`
                                #   refuse to start without it unless no_valve_enable says why
  no_valve_enable: null         # for a rig with no enable line: the reason, e.g. "bench rig,
                                #   supply air valved off by hand"; status and the log then carry
                                #   a standing warning
  valve_enable_pump: false      # true: the enable line is a charge pump, toggled on every tick
                                #   while enabled, for a retriggerable monostable or a safety
                                #   relay's watchdog input that powers the valve only while
                                #   the pulses come (docs/real-rig.md); false: a level
  valve:                        # Enfield LS-V15s proportional valve, 0-10 V command
    channel: Dev1/ao0
    min_v: 0.0                  # V, AO range; must hold rig.valve [min_v, max_v]
    max_v: 10.0                 # V (PCI-6221 AO: ±10 V)
  position:                     # Enfield ACTB-200-S10200 position signal, 0-10 V over the stroke
    kind: ai                    # ai: analog voltage; encoder: quadrature encoder on a counter
    ai:
      channel: Dev1/ai0
      terminal: RSE             # RSE | NRSE | DIFF (DIFF pairs aiK with ai(K+8))
      min_v: 0.0                # V, expected signal range -> PCI-6221 ±10 V input range
      max_v: 10.0               # V (scaled by rig.position.mm_per_v = 30.48 mm/V)
    encoder: null               # for kind: encoder, e.g. {counter: Dev1/ctr0, decoding: X4,
                                #   mm_per_pulse: 0.04 (mm per A/B pulse period), units: meters
                                #   (or ticks), initial_position_mm: 0.0, direction: 1}
  pressure_a:                   # Gems 1200SGG, chamber A, 0-10 V for 0-150 psi gauge
    channel: Dev1/ai1
    terminal: RSE
    min_v: 0.0                  # V (scaled by rig.pressure.kpa_per_v = 103.42 kPa/V)
    max_v: 10.0                 # V
  pressure_b:                   # Gems 1200SGG, chamber B
    channel: Dev1/ai2
    terminal: RSE
    min_v: 0.0                  # V
    max_v: 10.0                 # V
  limit_switches:               # Tezuo AZ8104 safety limit switch
    - line: Dev1/port0/line0
      active: low               # the line level that means tripped. low (fail-safe): a normally-
                                #   closed contact from +5 V holds the line high at rest; a trip,
                                #   a cut wire or a lost supply reads low (pull-down) = tripped.
                                #   high: a normally-open contact closing to +5 V on a trip; a
                                #   cut wire reads "not tripped" (a standing warning)
  check:                        # `rigd hal check --allow-motion`: one short pulse each way
    pulse_v: 0.5                # V from the null (at most 2 V)
    pulse_s: 0.2                # s per pulse (at most 1 s)
    clocked_s: 2.0              # s of hardware-timed ticks for `hal check --clocked` (a third of
                                #   them a clocked step of pulse_v, behind the low enable line)
    max_late_ticks: 0           # late ticks --clocked accepts before it exits 1
    readback_tolerance_v: 0.05  # V, AO read back at the pin (DevN/_ao0_vs_aognd) vs the null
    readback_channel: null      # AI the AO is read back on: null = DevN/_aoK_vs_aognd (internal),
                                #   or a spare DevN/aiK wired to the valve's AO pin
