# Real-time setup of the daemon's control loop (rigd run), applied before the first tick.
# Whatever the kernel does not permit is logged as "degraded" and the daemon carries on; see it
# in `rigd status`. Under systemd/rigd.service the unit's LimitRTPRIO= and LimitMEMLOCK= are
# what make these permitted for the unprivileged `rigd` user.
realtime:
  enabled: true          # false: run with the ordinary scheduler, memory not locked
  policy: fifo           # fifo | rr | other (SCHED_FIFO: run until it blocks, no time slicing)
  priority: 80           # 1..99 for fifo/rr; above the kernel's IRQ threads (50 on PREEMPT_RT),
                         # below its watchdog/migration threads (99); must be <= LimitRTPRIO
  cpu: null              # CPU (0-based) to pin the core process to, e.g. one isolated with
                         # isolcpus=; null = not pinned
  lock_memory: true      # mlockall(MCL_CURRENT|MCL_FUTURE): no page faults in the loop; done only
                         # with RLIMIT_MEMLOCK unlimited (or CAP_IPC_LOCK)
  freeze_gc: true        # gc.collect() then gc.freeze() after start-up: later collections skip
                         # everything allocated before the loop
  timer_slack_ns: 1      # the loop thread's timer slack (prctl PR_SET_TIMERSLACK) when it runs
                         # SCHED_OTHER: the kernel's 50 µs lets a sleep end up to 50 µs late;
                         # SCHED_FIFO/RR threads get none anyway; null = the kernel's
  cpu_dma_latency_us: null  # µs of CPU wake-up latency to hold in /dev/cpu_dma_latency (PM QoS,
                         # every CPU) while the core runs: 0 keeps idle CPUs polling, out of the
                         # idle states slow to leave (a VM's halted vCPU); costs power; needs
                         # write access to the device (root); null = not asked
  pacer_spin_us: null    # µs the wall pacer spins before each deadline instead of sleeping;
                         # null = adaptive (the measured oversleep's 95th percentile + 20 µs, at
                         # most a fifth of the period); the sample-clock pacer does not spin
  pacer_late_run: 0.5    # a tick that finds its deadline passed less than this fraction of a
                         # period ago runs at once, late (as after a late wake-up); the deadlines
                         # passed longer ago are skipped (missed periods); 0 = skip every one
