"""The figure of ``rigd identify physics --figure``: measured vs twin on the held-out records."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rigd.identify.physics.experiment import Experiment
from rigd.identify.physics.model import Twin, data_of
from rigd.identify.plots import _pyplot


def twin_plot(twin: Twin, values: np.ndarray, exp: Experiment, path: Path) -> None:
    plt = _pyplot()
    segs = exp.of("heldout")
    fig, axes = plt.subplots(3, max(1, len(segs)), figsize=(4.5 * max(1, len(segs)), 7),
                             layout="constrained", squeeze=False)  # fmt: skip
    labels = ("position [mm]", "pressure A [kPa]", "pressure B [kPa]")
    for j, seg in enumerate(segs):
        data = data_of([seg], twin.pn.atmosphere_kpa)
        sim = twin.replay(values, data)
        t = np.arange(len(data.valve_v)) * exp.dt_s
        for i in range(3):
            ax = axes[i][j]
            ax.plot(t, data.measured[:, i], lw=1.0, label="measured")
            ax.plot(t, sim[:, i], lw=1.0, ls="--", label="twin")
            ax.set_ylabel(labels[i])
        axes[0][j].set_title(seg.name, fontsize=9)
        axes[2][j].set_xlabel("time [s]")
    axes[0][0].legend()
    fig.savefig(path, dpi=120)
    plt.close(fig)
