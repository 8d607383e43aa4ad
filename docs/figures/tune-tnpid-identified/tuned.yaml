# Tuned by rigd tune: tnpid+fss on the identified plant (controllers.by_plant.identified).
# Command: rigd tune --controller tnpid+fss --plant identified --param controllers.pid.kp=log:2:100 --param controllers.pid.ki=log:0.001:1 --param controllers.pid.kd=log:0.01:10 --param controllers.tnpid.f=0:4 --param controllers.tnpid.g=log:1:100 --param controllers.tnpid.p=log:5:100 --param controllers.tnpid.q=0:50 --param controllers.tnpid.a=0:4 --param controllers.tnpid.b=log:0.5:50 --param controllers.fss.velocity_filter_hz=log:2:200 --reference step:0:30.48:10 --reference step:0:100:10 --reference step:200:-50:10 --reference step:100:10:10 --reference step:250:-150:10 --holdout step:50:60:10 --holdout step:280:-200:10 --holdout step:150:5:10 --holdout step:120:30.48:10 --holdout sine:150:40:0.2:10 --objective iae --max-overshoot 5 --sampler ga --trials 320 --batch 16 --seed 0
# rigd commit faa8b09; sampler ga, seed 0, budget 320 trials in batches of 16; objective iae.
# Constraints: no fault or following error; %OS <= 5 on every step; the checks section's stability checks pass.
# Tuning references: step:0:30.48:10 step:0:100:10 step:200:-50:10 step:100:10:10 step:250:-150:10
# Objective 2.3908 (the config's values: 2.0292).
# Held out: step:50:60:10 step:280:-200:10 step:150:5:10 step:120:30.48:10 sine:150:40:0.2:10: objective 3.0498 (the config's values: 3.3373).
# Use: rigd run --config THIS_FILE (laid over the default config), rigd simulate --config THIS_FILE, rigd check config THIS_FILE.
controllers:
  by_plant:
    identified:
      pid:
        kp: 2.001461630558772
        ki: 0.7904013196984705
        kd: 2.9411621978871962
      tnpid:
        f: 3.551848008693247
        g: 7.570897475618564
        e_max_p: 0.095
        p: 66.02466776360059
        q: 21.23180402922208
        r: 10.0
        e_max_i: 0.35
        a: 1.271302226417022
        b: 4.946117459311811
        e_max_d: 0.25
      fss:
        velocity_filter_hz: 28.892206670783025
        sign_width_mm_s: 0.0
