# Tuned by rigd tune: pid,pid+fss,tnpid,tnpid+fss on the pneumatic plant (controllers.by_plant.pneumatic).
# Command: rigd tune --controller pid,pid+fss,tnpid,tnpid+fss --plant pneumatic --param controllers.pid.kp=log:5:200 --param controllers.pid.ki=log:0.01:5 --param controllers.pid.kd=log:0.1:20 --param 'controllers.options.derivative_filter_hz=null|50.0|100.0|200.0|500.0' --reference step:0:30.48:10 --reference step:200:-50:10 --reference step:100:10:10 --reference step:250:-150:10 --reference step:0:100:30 --reference step:100:5:30 --reference sine:150:60:0.05:20 --holdout step:50:60:10 --holdout step:280:-200:10 --holdout step:150:5:10 --holdout step:120:30.48:10 --holdout sine:150:40:0.2:10 --objective iae=1,saturation=1 --max-overshoot 5 --max-hold-p2p 0.21 --max-ramp-saturation 0.3 --combine worst --sampler ga --trials 1152 --batch 16 --seed 0
# rigd commit e664959; sampler ga, seed 0, budget 1152 trials in batches of 16; objective iae=1,saturation=1.
# Constraints: no fault or following error; %OS <= 5 on every step; the checks section's stability checks pass; 0 -> 100 mm hold peak-to-peak <= 0.21 mm; slow ramp: valve at a clamp <= 30 % of ticks.
# Tuning references: step:0:30.48:10 step:200:-50:10 step:100:10:10 step:250:-150:10 step:0:100:30 step:100:5:30 sine:150:60:0.05:20
# Objective 0.21523 (the config's values: 0.22237).
# Held out: step:50:60:10 step:280:-200:10 step:150:5:10 step:120:30.48:10 sine:150:40:0.2:10: objective 0.28571 (the config's values: 0.32026).
# Use: rigd run --config THIS_FILE (laid over the default config), rigd simulate --config THIS_FILE, rigd check config THIS_FILE.
controllers:
  by_plant:
    pneumatic:
      pid:
        kp: 50.01627492639214
        ki: 0.3718178322139475
        kd: 4.905592230570795
      options:
        output_limit_v: null
        anti_windup: none
        back_calculation_gain: 1.0
        derivative_filter_hz: null
        derivative_on: error
