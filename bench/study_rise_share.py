"""What rising at the study's rig's pace alone costs of its IAE (docs/study.md, "The twin").

``python bench/study_rise_share.py``: the pneumatic plant's 0 -> 100 mm step with the study's
gains over 50 s; the IAE up to the first crossing of the target is the rise's; stretched in
time to the rig's published T_R (Table 9) it is what the rig's rise alone costs. Two shapes
beside it: a constant-velocity ramp and a first-order response of that T_R. Figures only.
"""

from __future__ import annotations

import math

import numpy as np

from rigd.analysis.measures import step_measures
from rigd.config.load import load_config
from rigd.controllers import make_controller
from rigd.offline.backends import make_sim_backend
from rigd.offline.runner import run_offline
from rigd.profiles import Step

# The study's Tables 9 and 10 (experiment): T_R (s) and IAE (mm·s) per law.
RIG_TR_S = {"pid": 0.895, "pid+fss": 0.943, "tnpid": 1.068, "tnpid+fss": 1.171}
RIG_IAE = {"pid": 128.0, "pid+fss": 113.7, "tnpid": 108.2, "tnpid+fss": 104.9}
STEP_MM = 100.0


def main() -> None:
    cfg = load_config()
    print("| law | rig IAE | rise at the rig's T_R: rigd's shape | ramp | first order | rest |")
    print("|---|---|---|---|---|---|")
    for law, tr in RIG_TR_S.items():
        backend = make_sim_backend(cfg, "pneumatic")
        backend.plant.reset(0.0)
        ctrl = make_controller(
            law, cfg.controllers, cfg.compensator_friction("pneumatic"), cfg.rig.position.mm_per_v
        )
        with backend:
            trace = run_offline(backend, ctrl, Step(0.0, STEP_MM), 50.0, cfg.rig)
        y = trace["position_mm"]
        m = step_measures(trace["t_s"], y, STEP_MM, 0.0)
        crossed = int(np.argmax(y >= STEP_MM)) or len(y)
        rise = float(np.sum(np.abs(STEP_MM - y[:crossed])) * backend.dt_s)
        assert m.rise_time_s is not None
        shape = rise * tr / m.rise_time_s
        ramp = STEP_MM * (tr / 0.8) / 2.0  # 10-90 % in T_R: the ramp lasts T_R / 0.8
        first = STEP_MM * tr / math.log(9.0)  # T_R = tau ln 9
        print(
            f"| {law} | {RIG_IAE[law]:g} | {shape:.1f} | {ramp:.1f} | {first:.1f} | "
            f"{RIG_IAE[law] - shape:.1f} |"
        )


if __name__ == "__main__":
    main()
