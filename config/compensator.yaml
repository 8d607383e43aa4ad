# The +Fss friction compensator's own friction parameters (docs/model.md §3, docs/rig-config.md).
# The friction section is the simulated plant's friction too; the compensator cancels that model
# unless a key is given here: each key given replaces the friction section's value for the
# compensator only (the plant keeps it), so the compensator can be tuned (rigd tune --param
# compensator.friction.fs_n=...) without changing the plant. Keys: fc_n, fs_n, vs_mm_s,
# fv_n_s_per_mm, kf_v_per_n; per plant under by_plant.<identified|pneumatic|rig>.friction, laid
# over these. Empty (shipped): the study's law, the compensator's model is the friction section.
compensator:
  friction: {}
  by_plant: {}
