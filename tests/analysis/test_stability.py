"""Stability checks: poles, margins, Nyquist and Popov against independent computations."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.signal
from scipy.optimize import brentq, minimize_scalar
from typer.testing import CliRunner

from rigd.analysis.stability import (
    ChecksConfig,
    analyse,
    enforce,
    margins,
    plant_polynomials,
    popov_sector,
)
from rigd.cli import app
from rigd.config.load import Config, ConfigError, load_config
from rigd.controllers import gain_d, gain_i, gain_p
from rigd.schema import FrozenMap

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


def hand_plant(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """G(s) read off the companion form of docs/model.md §2: B = e1, N = C, D = s^3 - a0 s^2 ..."""
    a = cfg.sim.identified.a
    assert cfg.sim.identified.b == (1.0, 0.0, 0.0) and a[1] == (1.0, 0.0, 0.0)
    assert a[2] == (0.0, 1.0, 0.0)
    den = np.array([1.0, -a[0][0], -a[0][1], -a[0][2]])
    return np.array(cfg.sim.identified.c), den


def hand_poles(num: np.ndarray, den: np.ndarray, kp: float, ki: float, kd: float) -> np.ndarray:
    """Roots of s D(s) + (Kd s^2 + Kp s + Ki) N(s), the PID loop's characteristic polynomial."""
    char = np.polyadd(np.polymul([1.0, 0.0], den), np.polymul([kd, kp, ki], num))
    return np.sort_complex(np.roots(char))


def assert_roots_close(got: tuple[complex, ...], want: np.ndarray, rel: float = 1e-8) -> None:
    got_a = np.sort_complex(np.array(got))
    assert got_a.size == want.size
    for g, w in zip(got_a, want, strict=True):
        assert abs(g - w) <= rel * abs(w), (g, w)


def test_plant_polynomials_match_ss2tf_and_the_spec(cfg: Config) -> None:
    num, den = plant_polynomials(cfg.sim.identified)
    ident = cfg.sim.identified
    b_ss, a_ss = scipy.signal.ss2tf(
        np.array(ident.a), np.array(ident.b).reshape(-1, 1), np.array([ident.c]), [[ident.d]]
    )
    np.testing.assert_allclose(den, a_ss, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(num, np.trim_zeros(b_ss[0], "f"), rtol=1e-10, atol=1e-15)
    hn, hd = hand_plant(cfg)
    np.testing.assert_allclose(num, hn, rtol=1e-10)
    np.testing.assert_allclose(den, hd, rtol=1e-12)
    facts = analyse(cfg, ["pid"]).plant
    assert facts.dc_gain == pytest.approx(-0.002041 / 0.000085, rel=1e-9)  # -24.01
    rhp_zeros = [z for z in facts.zeros if z.real > 0]
    assert len(rhp_zeros) == 1 and rhp_zeros[0].real == pytest.approx(0.01386, abs=5e-5)


def test_pid_poles_agree_with_the_hand_built_polynomial(cfg: Config) -> None:
    g = cfg.controllers.pid
    rep = analyse(cfg, ["pid"])
    (loop,) = rep.controllers[0].loops
    want = hand_poles(*hand_plant(cfg), g.kp, g.ki, g.kd)
    assert_roots_close(loop.poles, want)
    # docs/model.md §2: the slow right-half-plane pole, reported, not hidden.
    (rhp,) = loop.rhp_poles
    assert rhp.imag == 0.0
    assert rhp.real == pytest.approx(0.0137, abs=1e-4)
    assert 1.0 / rhp.real == pytest.approx(73.0, abs=1.0)


def test_tnpid_frozen_poles_agree_with_the_hand_built_polynomial(cfg: Config) -> None:
    g, tn = cfg.controllers.pid, cfg.controllers.tnpid
    rep = analyse(cfg, ["tnpid"])
    k0, kmax = rep.controllers[0].loops
    num, den = hand_plant(cfg)
    want0 = hand_poles(num, den, g.kp * gain_p(0, tn), g.ki * gain_i(0, tn), g.kd * gain_d(0, tn))
    wantm = hand_poles(
        num,
        den,
        g.kp * gain_p(tn.e_max_p, tn),
        g.ki * gain_i(tn.e_max_i, tn),
        g.kd * gain_d(tn.e_max_d, tn),
    )
    assert_roots_close(k0.poles, want0)
    assert_roots_close(kmax.poles, wantm)
    assert kmax.kp == pytest.approx(10 * 2.4616, rel=1e-4)
    assert kmax.ki == pytest.approx(0.1925 * 0.01768, rel=1e-3)
    for loop in (k0, kmax):
        assert len(loop.rhp_poles) == 1 and 0.013 < loop.rhp_poles[0].real < 0.0145


def test_fss_variants_share_the_base_linear_part(cfg: Config) -> None:
    rep = analyse(cfg)
    by = {c.name: c for c in rep.controllers}
    assert by["pid+fss"].loops == by["pid"].loops
    assert by["tnpid+fss"].popov == by["tnpid"].popov
    assert any("outside the linear loop" in n for n in by["tnpid+fss"].notes)
    assert not any("outside the linear loop" in n for n in by["tnpid"].notes)


def _freqs(b: np.ndarray, a: np.ndarray, w: float) -> complex:
    return complex(scipy.signal.freqs(b, a, worN=[w])[1][0])


def test_margins_against_scipy_freqs_hand_check(cfg: Config) -> None:
    g = cfg.controllers.pid
    num, den = hand_plant(cfg)
    ol_num, ol_den = np.polymul([g.kd, g.kp, g.ki], num), np.polymul([1.0, 0.0], den)
    (loop,) = analyse(cfg, ["pid"]).controllers[0].loops
    # Gain crossover: |L(jw)| = 1, bracketed on a scipy.signal.freqs grid.
    w = np.geomspace(1e-4, 1e3, 20001)
    _, lw = scipy.signal.freqs(ol_num, ol_den, worN=w)
    k = np.flatnonzero(np.diff(np.sign(np.abs(lw) - 1.0)))
    assert k.size == 1
    wc = brentq(lambda x: abs(_freqs(ol_num, ol_den, x)) - 1.0, w[k[0]], w[k[0] + 1], xtol=1e-14)
    lc = _freqs(ol_num, ol_den, wc)
    pm = 180.0 + math.degrees(math.atan2(lc.imag, lc.real))
    assert loop.margins.gain_crossover_rad_s == pytest.approx(wc, rel=1e-8)
    assert loop.margins.phase_margin_deg == pytest.approx(pm, abs=1e-6)
    # No crossing of the negative real axis for w > 0: the gain margin is infinite.
    cross = np.flatnonzero(np.diff(np.sign(lw.imag)))
    assert all(lw.real[i] > 0 for i in cross)
    assert loop.margins.gain_margin is None


def test_margins_on_a_textbook_loop() -> None:
    # L = 6 K/((s+1)(s+2)(s+3)): the negative real axis is crossed at w = sqrt(11) where
    # |L| = 6K/60, so the gain margin is 10/K exactly.
    den = np.poly([-1.0, -2.0, -3.0])
    m = margins(np.array([6.0 * 2.0]), den)
    assert m.phase_crossover_rad_s == pytest.approx(math.sqrt(11.0), rel=1e-9)
    assert m.gain_margin == pytest.approx(5.0, rel=1e-9)
    assert m.gain_margin_db == pytest.approx(20 * math.log10(5.0), rel=1e-9)


def test_margins_match_python_control_when_installed(cfg: Config) -> None:
    control = pytest.importorskip("control")
    num, den = plant_polynomials(cfg.sim.identified)
    for loop in analyse(cfg, ["pid", "tnpid"]).controllers[0].loops:
        lc = control.tf([loop.kd, loop.kp, loop.ki], [1, 0]) * control.tf(num, den)
        gm, pm, _, _, wpc, _ = control.stability_margins(lc)
        assert loop.margins.gain_margin is None and math.isinf(gm)
        assert loop.margins.phase_margin_deg == pytest.approx(pm, abs=1e-4)
        assert loop.margins.gain_crossover_rad_s == pytest.approx(wpc, rel=1e-5)


def _with_plant(cfg: Config, poles: list[float], gain: float, kp: float, ki: float) -> Config:
    """The config with a companion-form plant gain/prod(s - p) and PID gains (Kd = 0)."""
    d = np.poly(poles)
    ident = dataclasses.replace(
        cfg.sim.identified,
        a=(tuple(-d[1:]), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
        c=(0.0, 0.0, gain),
    )
    pid = dataclasses.replace(cfg.controllers.pid, kp=kp, ki=ki, kd=0.0)
    return dataclasses.replace(
        cfg,
        sim=dataclasses.replace(cfg.sim, identified=ident),
        controllers=dataclasses.replace(cfg.controllers, pid=pid),
    )


@pytest.mark.parametrize(("kp", "ki", "z"), [(1.0, 0.1, 0), (20.0, 0.1, 2), (0.0, 0.0, 0)])
def test_nyquist_count_matches_poles_on_other_loops(
    cfg: Config, kp: float, ki: float, z: int
) -> None:
    # 6/((s+1)(s+2)(s+3)): P = 0; critical proportional gain 10 (see the textbook loop above).
    if kp == 0.0:
        kp, ki = 5.0, 0.0  # P only: no integrator to indent around
    c2 = _with_plant(cfg, [-1.0, -2.0, -3.0], 6.0, kp, ki)
    (loop,) = analyse(c2, ["pid"]).controllers[0].loops
    ny = loop.nyquist
    assert ny.open_loop_rhp_poles == 0
    assert ny.encirclements_cw == z
    assert ny.closed_loop_rhp == ny.rhp_from_poles == len(loop.rhp_poles) == z
    assert ny.consistent


def test_nyquist_on_the_identified_plant_counts_the_slow_pole(cfg: Config) -> None:
    for c in analyse(cfg).controllers:
        for loop in c.loops:
            ny = loop.nyquist
            assert (ny.open_loop_rhp_poles, ny.open_loop_axis_poles) == (0, 1)
            assert ny.encirclements_cw == 1 and ny.closed_loop_rhp == 1 and ny.consistent


def _popov_by_hand(h_num: np.ndarray, h_den: np.ndarray) -> float:
    """Largest k with some q >= 0: Re[(1 + jwq) H(jw)] + 1/k > 0, by a different route: scipy
    freqs on its own grid, and a bounded search over log10(q)."""
    w = np.geomspace(1e-7, 1e7, 300001)
    _, hw = scipy.signal.freqs(h_num, h_den, worN=w)

    def neg_m(logq: float) -> float:
        q = 10.0**logq
        return -float(np.min(hw.real - q * w * hw.imag))

    grid = np.linspace(-6, 6, 241)
    i = int(np.argmin([neg_m(x) for x in grid]))
    res = minimize_scalar(
        neg_m, bounds=(grid[max(i - 1, 0)], grid[min(i + 1, 240)]), method="bounded"
    )
    best = max(-res.fun, -neg_m(grid[i]), float(np.min(hw.real)))  # the last is q = 0
    assert best < 0.0
    return -1.0 / best


def test_popov_integral_term_reproduces_a_hand_computation(cfg: Config) -> None:
    g, tn = cfg.controllers.pid, cfg.controllers.tnpid
    num, den = hand_plant(cfg)
    pop = analyse(cfg, ["tnpid"]).controllers[0].popov
    for rest_at, e_p, e_d in (("K(0)", 0.0, 0.0), ("K(e_max)", tn.e_max_p, tn.e_max_d)):
        kp_r, kd_r = g.kp * gain_p(e_p, tn), g.kd * gain_d(e_d, tn)
        # H_I = Ki G / (s (1 + G (Kp' + Kd' s))) = Ki N / (s (D + N (Kd' s + Kp'))).
        h_num = g.ki * num
        h_den = np.polymul([1.0, 0.0], np.polyadd(den, np.polymul([kd_r, kp_r], num)))
        want = _popov_by_hand(h_num, h_den)
        (term,) = [p for p in pop if p.term == "I" and p.rest_at == rest_at]
        assert term.k_max == pytest.approx(want, rel=1e-3)
        # The study's clipped K_I range [K_I(e_max), K_I(0)] = [0.01768, 0.02941].
        assert term.k_range == pytest.approx((0.017683, 0.029412), abs=1e-6)
        # What the code computes, whatever the study's 0.0293: here the sector is far wider.
        assert term.inside and term.k_max > 0.0293
        # The linear part contains the loop without the I term, which has the slow RHP pole.
        assert term.linear_part_rhp and not term.premise_holds


@pytest.mark.parametrize("term", ["P", "D"])
def test_popov_p_and_d_terms_reproduce_a_hand_computation(cfg: Config, term: str) -> None:
    g, tn = cfg.controllers.pid, cfg.controllers.tnpid
    num, den = hand_plant(cfg)
    pop = analyse(cfg, ["tnpid"]).controllers[0].popov
    s = [1.0, 0.0]
    for rest_at, at in (("K(0)", 0.0), ("K(e_max)", 1.0)):
        kp_r = g.kp * gain_p(at * tn.e_max_p, tn)
        ki_r = g.ki * gain_i(at * tn.e_max_i, tn)
        kd_r = g.kd * gain_d(at * tn.e_max_d, tn)
        if term == "P":  # H_P = Kp G/(1 + G (Ki'/s + Kd' s)) = Kp s N / (s D + N (Kd' s^2 + Ki'))
            h_num = g.kp * np.polymul(s, num)
            h_den = np.polyadd(np.polymul(s, den), np.polymul([kd_r, 0.0, ki_r], num))
        else:  # H_D = Kd s G/(1 + G (Kp' + Ki'/s)) = Kd s^2 N / (s D + N (Kp' s + Ki'))
            h_num = g.kd * np.polymul([1.0, 0.0, 0.0], num)
            h_den = np.polyadd(np.polymul(s, den), np.polymul([kp_r, ki_r], num))
        (got,) = [p for p in pop if p.term == term and p.rest_at == rest_at]
        assert_roots_close(got.linear_part_poles, np.sort_complex(np.roots(h_den)), rel=1e-8)
        if term == "P":
            assert got.k_max == pytest.approx(_popov_by_hand(h_num, h_den), rel=1e-3)
        else:  # the D verdict is the circle criterion (q = 0): -1 / min Re H
            w = np.geomspace(1e-7, 1e7, 300001)
            _, hw = scipy.signal.freqs(h_num, h_den, worN=w)
            assert got.k_max_circle == pytest.approx(-1.0 / float(np.min(hw.real)), rel=1e-4)


def test_popov_sector_on_known_second_order_lag() -> None:
    # H = 1/(s+1)^2: Popov admits every sector (k unbounded, q > 0); with q = 0 (circle) the
    # bound is -1/min Re H = 8, at w = sqrt(3).
    den = np.poly([-1.0, -1.0])
    k, q = popov_sector(np.array([1.0]), den)
    assert k is None and q > 0
    k0, _ = popov_sector(np.array([1.0]), den, time_varying=True)
    assert k0 == pytest.approx(8.0, rel=1e-6)


def test_popov_proportional_term_and_strict_mode(cfg: Config) -> None:
    pop = analyse(cfg, ["tnpid"]).controllers[0].popov
    p0 = next(p for p in pop if p.term == "P" and p.rest_at == "K(0)")
    pm = next(p for p in pop if p.term == "P" and p.rest_at == "K(e_max)")
    assert p0.inside and p0.k_max is not None and p0.k_max > p0.k_range[1]
    assert not pm.inside and pm.k_max is not None and pm.k_max < pm.k_range[1]
    strict = dataclasses.replace(cfg, checks=dataclasses.replace(cfg.checks, popov_strict=True))
    msgs = enforce(strict)
    assert msgs and all("P term (rest at K(e_max))" in m for m in msgs)
    assert {m.split(":")[0] for m in msgs} == {"tnpid", "tnpid+fss"}


def test_enforce_shipped_config_passes_and_rhp_is_refused_when_not_allowed(cfg: Config) -> None:
    assert enforce(cfg) == []
    no_rhp = dataclasses.replace(cfg, checks=ChecksConfig(allow_rhp_poles=False))
    msgs = enforce(no_rhp, ["pid"])
    assert msgs and "+0.0137381" in msgs[0] and "allow_rhp_poles" in msgs[0]
    assert "[identified model (sim.identified)]" in msgs[0]
    pm = dataclasses.replace(cfg, checks=dataclasses.replace(cfg.checks, min_phase_margin_deg=40.0))
    assert any("phase margin: 31.9 deg" in m for m in enforce(pm, ["pid"]))


def _config_copy(tmp_path: Path, checks_yaml: str) -> Path:
    d = tmp_path / "cfg"
    shutil.copytree(CONFIG_DIR, d)
    (d / "checks.yaml").write_text(checks_yaml)
    return d


def test_checks_section_validation(tmp_path: Path) -> None:
    d = _config_copy(tmp_path, "checks:\n  allow_rhp_poles: true\n  rhp_reason: ''\n")
    with pytest.raises(ConfigError) as err:
        load_config(d)
    assert any(i.key == "checks.rhp_reason" for i in err.value.issues)
    (d / "checks.yaml").unlink()
    assert load_config(d).checks == ChecksConfig()  # the section is optional, strict default


def test_cli_check_stability_prints_the_pole_and_exits_by_the_checks(tmp_path: Path) -> None:
    runner = CliRunner()
    ident = ["--gains", "identified"]
    res = runner.invoke(app, ["check", "stability", "--config", str(CONFIG_DIR), *ident])
    assert res.exit_code == 0, res.output
    assert "UNSTABLE: right-half-plane pole +0.0137381 s^-1 (time constant 72.8 s)" in res.output
    assert "Z = N + P = 1" in res.output and "all configured checks pass" not in res.output
    # The RHP pole is beside an advisory verdict that names the key allowing it and its reason.
    assert "ADVISORY pid: PID: closed-loop poles: right-half-plane pole(s) at +0.0137381" in (
        res.output.replace("\n   ", "")
    )
    verdict = res.output[res.output.index("Verdict: ") :].replace("\n ", "")
    assert verdict.startswith("Verdict: advisory:") and "checks.allow_rhp_poles" in verdict
    assert "(model: identified model (sim.identified))" in verdict
    d = _config_copy(tmp_path, "checks:\n  allow_rhp_poles: false\n")
    res = runner.invoke(
        app, ["check", "stability", "--config", str(d), "--controller", "pid", *ident]
    )
    assert res.exit_code == 1
    assert "FAIL pid: PID: closed-loop poles: right-half-plane pole(s) at +0.0137381" in res.output
    assert "Verdict: fail: 1 of 2 checks pass, 1 fail" in res.output
    res = runner.invoke(app, ["check", "stability", "--config", str(CONFIG_DIR), "--json", *ident])
    doc = json.loads(res.output)
    assert doc["failures"] == [] and doc["verdict"] == "advisory"
    assert doc["model"]["name"] == "identified model (sim.identified)"
    rhp = [v for v in doc["verdicts"] if v["check"] == "closed-loop poles"]
    assert rhp and all(v["status"] == "advisory" for v in rhp)
    assert all(v["because"].startswith("allowed by checks.allow_rhp_poles") for v in rhp)
    pid = doc["controllers"][0]
    assert pid["name"] == "pid" and pid["loops"][0]["rhp_poles"][0]["re"] == pytest.approx(
        0.0137381, abs=1e-7
    )


def test_the_pneumatic_gains_are_checked_on_the_pneumatic_plants_linearisation(
    cfg: Config,
) -> None:
    from hal.sim.pneumatic_linear import linearise

    g = cfg.controllers_for("pneumatic").pid
    assert g != cfg.controllers_for("identified").pid  # the shipped by_plant override
    rep = analyse(cfg, ["pid"], gains_for="pneumatic")
    assert rep.gains_for == "pneumatic" and rep.model.name.startswith("pneumatic plant linearised")
    (loop,) = rep.controllers[0].loops
    assert (loop.kp, loop.ki, loop.kd) == (g.kp, g.ki, g.kd)
    # The loop's poles are those of the linearised state space closed by the PID, built here
    # independently: the plant (A, B, C) with the controller's integrator state, u = -C(s) y.
    lp = linearise(cfg.sim.pneumatic, cfg.rig, cfg.friction)
    a, b, c = np.array(lp.a), np.array(lp.b), np.array(lp.c)
    n = a.shape[0]
    # States (x, z = integral of y): u = -(kp y + ki z + kd dy/dt), dy/dt = c a x (c b = 0).
    acl = np.zeros((n + 1, n + 1))
    acl[:n, :n] = a - np.outer(b, g.kp * c + g.kd * (c @ a))
    acl[:n, n] = -b * g.ki
    acl[n, :n] = c
    assert abs(float(c @ b)) == 0.0
    assert_roots_close(loop.poles, np.sort_complex(np.linalg.eigvals(acl)), rel=1e-6)
    # Not the study's identified model's poles (those are the identified gains' check).
    ident = analyse(cfg, ["pid"], gains_for="identified")
    assert ident.model.name == "identified model (sim.identified)"
    assert rep.plant.poles != ident.plant.poles
    res = CliRunner().invoke(
        app, ["check", "stability", "--config", str(CONFIG_DIR), "--gains", "pneumatic"]
    )
    assert "gains: controllers_for('pneumatic')" in res.output
    assert "Model: pneumatic plant linearised at 152.4 mm" in res.output
    # The default is the plant `rigd run --sim` drives (sim.plant).
    default = CliRunner().invoke(app, ["check", "stability", "--config", str(CONFIG_DIR)])
    assert cfg.sim.plant == "pneumatic" and default.output == res.output
    bad = CliRunner().invoke(app, ["check", "stability", "--gains", "moon"])
    assert bad.exit_code == 2 and "--gains must be one of identified, pneumatic, rig" in bad.output


def test_run_refusal_helper(cfg: Config, capsys: pytest.CaptureFixture[str]) -> None:
    import typer

    from rigd.cli.stability import refuse_unless_checks_pass

    # The shipped config may run; the verdict line comes back for the daemon's log.
    line = refuse_unless_checks_pass(cfg, "identified", force=False)
    assert capsys.readouterr().err == ""
    assert line.startswith("advisory:") and "allow_rhp_poles" in line
    assert "no model of this rig" in refuse_unless_checks_pass(cfg, "rig", force=False)
    strict = dataclasses.replace(cfg, checks=ChecksConfig(allow_rhp_poles=False))
    with pytest.raises(typer.Exit) as exc:
        refuse_unless_checks_pass(strict, "identified", force=False)
    assert exc.value.exit_code == 1
    err = capsys.readouterr().err
    assert "stability checks failed:" in err and "+0.0137381" in err and "--force" in err
    refuse_unless_checks_pass(strict, "identified", force=True)
    assert "running anyway: --force" in capsys.readouterr().err


def test_derivative_filter_is_part_of_the_loop(cfg: Config) -> None:
    opts = dataclasses.replace(cfg.controllers.options, derivative_filter_hz=5.0)
    c2 = dataclasses.replace(cfg, controllers=dataclasses.replace(cfg.controllers, options=opts))
    g = cfg.controllers.pid
    tau = 1.0 / (2.0 * math.pi * 5.0)
    num, den = hand_plant(cfg)
    # C = Kp + Ki/s + Kd s/(tau s + 1): s (tau s + 1) D + [(Kp s + Ki)(tau s + 1) + Kd s^2] N.
    nc = np.polyadd(np.polymul([g.kp, g.ki], [tau, 1.0]), [g.kd, 0.0, 0.0])
    char = np.polyadd(np.polymul(np.polymul([1.0, 0.0], [tau, 1.0]), den), np.polymul(nc, num))
    (loop,) = analyse(c2, ["pid"]).controllers[0].loops
    assert loop.derivative_tau_s == pytest.approx(tau)
    assert_roots_close(loop.poles, np.sort_complex(np.roots(char)))
    assert loop.nyquist.consistent and loop.nyquist.closed_loop_rhp == len(loop.rhp_poles)


def test_the_rig_without_a_model_is_advisory_and_with_one_is_judged(cfg: Config) -> None:
    from rigd.analysis.stability import overall, summary, verdicts

    strict = dataclasses.replace(cfg, checks=ChecksConfig(allow_rhp_poles=False))
    rep = analyse(strict, ["pid"], gains_for="rig")
    assert rep.model.advisory and "no model of this rig" in rep.model.name
    vs = verdicts(rep)
    # The RHP pole that fails on the identified plant is advisory here: no model of this rig.
    assert overall(vs) == "advisory" and not [v for v in vs if v.status == "fail"]
    assert vs[0].check == "model" and "checks.rig_model is null" in vs[0].because
    assert enforce(strict, ["pid"], gains_for="rig") == []
    assert enforce(strict, ["pid"], gains_for="identified") != []
    assert "no model of this rig" in summary(vs)
    # With the rig's own model (here the identified one under its rig name), it is enforced.
    own = dataclasses.replace(
        strict, checks=dataclasses.replace(strict.checks, rig_model=cfg.sim.identified)
    )
    msgs = enforce(own, ["pid"], gains_for="rig")
    assert msgs and msgs[0].endswith("[rig's identified model (checks.rig_model)]")


def test_a_failed_checks_excess_grades_how_far_it_fails(cfg: Config) -> None:
    from rigd.analysis.stability import verdicts, violation

    strict = dataclasses.replace(cfg, checks=dataclasses.replace(cfg.checks, popov_strict=True))
    rep = analyse(strict, ["tnpid"], gains_for="identified")
    vs = verdicts(rep)
    (fail,) = [v for v in vs if v.status == "fail"]
    p = next(t for t in rep.controllers[0].popov if t.term == "P" and t.rest_at == "K(e_max)")
    assert p.k_max is not None
    assert fail.excess == pytest.approx(math.log(p.k_range[1] / p.k_max))  # ln(2.46 / 2.23)
    assert violation(vs) == fail.excess and all(v.excess == 0.0 for v in vs if v.status == "pass")
    no_rhp = dataclasses.replace(cfg, checks=ChecksConfig(allow_rhp_poles=False))
    (rhp,) = [v for v in verdicts(analyse(no_rhp, ["pid"])) if v.status == "fail"]
    assert rhp.excess == pytest.approx(0.0137381, abs=1e-7)  # the RHP pole's real part


def test_by_plant_rules_replace_the_section_for_that_plant(cfg: Config) -> None:
    from rigd.analysis.stability import ChecksRules

    assert cfg.checks.for_plant("pneumatic") != cfg.checks.rules()  # the shipped override
    rules = ChecksRules(min_phase_margin_deg=10.0)
    chk = dataclasses.replace(cfg.checks, by_plant=FrozenMap({"pneumatic": rules}))
    c2 = dataclasses.replace(cfg, checks=chk)
    msgs = enforce(c2, ["pid"], gains_for="pneumatic")
    # The shipped pneumatic gains: phase margin -14.8 deg and the 36 Hz RHP pair, both enforced.
    assert any("phase margin: -14.8 deg" in m for m in msgs)
    assert any("+24.3843-228.55j" in m and "allow_rhp_poles is false" in m for m in msgs)
    assert enforce(c2, ["pid"], gains_for="identified") == []  # the section's own rules


def test_tune_rows_say_the_verdict_in_check_stabilitys_words(cfg: Config) -> None:
    from rigd.analysis.stability import summary, verdicts
    from rigd.studies.trials import _checks
    from rigd.studies.tuning.report import stability_text

    row = _checks(cfg, "tnpid", "pneumatic")
    rep = analyse(cfg, ["tnpid"], gains_for="pneumatic")
    assert row["checks.summary"] == summary(verdicts(rep))
    assert row["checks.verdict"] == "advisory" and row["checks.model"] == rep.model.name
    assert row["checks.rhp_poles"] == 2

    class _Ev:
        def __init__(self, row: dict[str, object]) -> None:
            self.row = row

    text = stability_text(_Ev(row))  # type: ignore[arg-type]
    assert text.startswith(row["checks.summary"] + "; RHP poles 2")
    assert "pass; RHP poles" not in text


@pytest.mark.parametrize(("factor", "z"), [(1.0 - 1e-7, 0), (1.0 + 1e-7, 2)])
def test_nyquist_resolves_a_pole_pair_next_to_the_axis(factor: float, z: int) -> None:
    from rigd.analysis.stability.criteria import nyquist

    # L = K / (s (s + 1)(s + 2)): K = 6 puts the closed-loop pair on +-j sqrt(2); 1e-7 either
    # side leaves it 1e-8 s^-1 from the axis, far inside the contour's grid spacing there.
    num, den = np.array([6.0 * factor]), np.poly([0.0, -1.0, -2.0])
    poles = np.roots(np.polyadd(den, num))
    ny = nyquist(num, den, poles)
    assert ny.consistent and ny.closed_loop_rhp == z == ny.rhp_from_poles
