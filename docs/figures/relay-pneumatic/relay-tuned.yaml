# Relay autotuning (rigd experiment relay) on sim:pneumatic: controllers.by_plant.pneumatic.pid, the four laws' base gains.
# Relay ±1 V, hysteresis 0.1 mm at 150 mm; 9 cycles measured: a 1.982 mm, Tu 0.241 s; Ku 19.6 V/V; rule tyreus-luyben-pi.
# Recording: /tmp/freqd/state/runs/20261224T044729.588Z_pid
# Use: rigd run --config THIS_FILE (laid over the default config), rigd simulate --config THIS_FILE.
controllers:
  by_plant:
    pneumatic:
      pid:
        kp: 6.125722058375576
        ki: 11.55360629647275
        kd: 0.0
