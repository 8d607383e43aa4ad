# The daemon (rigd run): control socket, who may use it, overrun policy, move defaults.
daemon:
  socket_path: /run/rigd/rigd.sock  # control socket; rigd run --socket PATH overrides
  socket_group: rigd            # group owning the socket (mode 0660); null: the daemon's group
  allowed_uids: []              # peers allowed besides root and the daemon's own uid
  allowed_gids: []              # peers whose primary or supplementary group id is listed
                                # (members of socket_group are always allowed)
  max_request_bytes: 4096       # bytes, a longer request line is refused and the connection closed
  max_clients: 16               # connections at once; root and the daemon's own uid may
                                # open one more, so an administrator can always get in
  max_clients_per_uid: 8        # connections at once from one uid (root is not limited)
  request_timeout_s: 10.0       # s, a connection that has not completed a request line this
                                # long after its last one (or its accept) is closed; blank
                                # lines do not count (docs/protocol.md)
  reply_timeout_s: 2.0          # s, a command's deadline: the core refuses one it takes later
                                # ("expired, not executed"); the reply is always definite
  watchdog_ms: 20.0             # ms, the supervisor's watchdog: a core that has completed no
                                # tick this long (20 periods at 1 kHz) is killed, the valve
                                # nulled on a fresh task and 'core stalled' latched. Long
                                # enough that a real-time core does not trip it (its worst
                                # wake-up is well under 1 ms), short because the stalled
                                # core's last command drives the piston until then
                                # (docs/safety.md); the charge pump's monostable acts sooner
  max_commands_in_flight: 4     # commands one connection may have waiting for the loop (its own
                                # queue; the server hands the loop one command at a time, the
                                # connections in turn); one more is answered with an error, not run
  state_dir: /var/lib/rigd      # where rigd keeps runs and state
  metrics_port: null            # TCP port of `rigd exporter` (Prometheus metrics, e.g. 9477;
                                # --port overrides); null: off (docs/metrics.md)
  metrics_address: 127.0.0.1    # address `rigd exporter` listens on (localhost only by default)
  overrun:                      # the real rig's rules (the simulator has its own, sim.overrun)
                                # a tick that misses its deadline skips whole periods (counted)
    max_consecutive: 10         # this many overrunning ticks in a row is a fault; null: off
    budget_count: 100           # more than this many overruns ...
    budget_window_s: 10.0       # s, ... within this window is a fault; budget_count null: off
    max_stall_s: 0.1            # s, one overrun skipping more than this is a fault (the valve
                                # held its last command that long, blind); null: off
  move:                         # what rigd move does unless told otherwise
    profile: min_jerk           # step | ramp | min_jerk
    max_velocity_mm_s: 50.0     # mm/s, peak speed of ramp and min_jerk
  relay:                        # rigd experiment relay (relay autotuning, docs/tuning.md)
    max_amplitude_v: 2.0        # V, largest relay amplitude around the null: the valve is driven
                                # open-loop at null +- d; at 2 V (40 % of the half range) the
                                # pneumatic sim's limit cycle stays a few mm
    max_cycles: 20              # most limit cycles one relay runs: a settle and ten measured
  switch:                       # rigd switch
    min_interval_s: 0.5         # s, a switch sooner than this after the last is refused: each
                                # bumpless switch holds the valve's command for a tick, and a
                                # storm of them froze the valve and ran the piston away
