# Tuned by rigd tune: tnpid+fss on the pneumatic plant (controllers.by_plant.pneumatic).
# Command: rigd tune --controller tnpid+fss --plant pneumatic --param controllers.pid.kp=log:2:100 --param controllers.pid.ki=log:0.001:1 --param controllers.pid.kd=log:0.01:10 --param controllers.tnpid.f=0:4 --param controllers.tnpid.g=log:1:100 --param controllers.tnpid.p=log:5:100 --param controllers.tnpid.q=0:50 --param controllers.tnpid.a=0:4 --param controllers.tnpid.b=log:0.5:50 --param controllers.fss.velocity_filter_hz=log:2:200 --reference step:0:30.48:10 --reference step:0:100:10 --reference step:200:-50:10 --reference step:100:10:10 --reference step:250:-150:10 --holdout step:50:60:10 --holdout step:280:-200:10 --holdout step:150:5:10 --holdout step:120:30.48:10 --holdout sine:150:40:0.2:10 --objective iae --max-overshoot 5 --sampler ga --trials 320 --batch 16 --seed 0
# rigd commit faa8b09; sampler ga, seed 0, budget 320 trials in batches of 16; objective iae.
# Constraints: no fault or following error; %OS <= 5 on every step; the checks section's stability checks pass.
# Tuning references: step:0:30.48:10 step:0:100:10 step:200:-50:10 step:100:10:10 step:250:-150:10
# Objective 0.1131 (the config's values: 0.12684).
# Held out: step:50:60:10 step:280:-200:10 step:150:5:10 step:120:30.48:10 sine:150:40:0.2:10: objective 0.20931 (the config's values: 0.14866).
# Use: rigd run --config THIS_FILE (laid over the default config), rigd simulate --config THIS_FILE, rigd check config THIS_FILE.
controllers:
  by_plant:
    pneumatic:
      pid:
        kp: 49.774884960242474
        ki: 0.12326968177470711
        kd: 1.7201714351601867
      tnpid:
        f: 3.099336970729803
        g: 22.747829426432695
        e_max_p: 0.095
        p: 5.3806879927501745
        q: 17.581557294443872
        r: 10.0
        e_max_i: 0.35
        a: 1.7242427043273643
        b: 35.85729025066394
        e_max_d: 0.25
      fss:
        velocity_filter_hz: 148.28056091697127
        sign_width_mm_s: 0.0
