"""Fuzzy controllers: compiled surfaces vs scikit-fuzzy, FPID, FSMC."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehra
from ehra.controllers import fpid, fsmc, fuzzy, get_controller, make_gains, pid
from ehra.errors import ConfigError, ParameterError
from ehra.presets import get_preset
from ehra.references import Ref
from ehra.sensors import Obs
from ehra.sim import simulate

RULE_BASES = list(fuzzy.RULE_BASES.values())
IDS = [rb.name for rb in RULE_BASES]


# ---------------------------------------------------------------------------
# compiled surfaces
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("rb", RULE_BASES, ids=IDS)
def test_surface_equals_skfuzzy_on_grid_and_bounded_between(rb):
    """The shipped/compiled surface is scikit-fuzzy's inference at the grid nodes (so the
    cache is not stale and the lookup indexes the grid correctly) and stays within the
    measured interpolation error between them."""
    rng = np.random.default_rng(1)
    n = fuzzy.GRID_SIZE
    table = fuzzy.surface(rb)
    assert table.shape == (n, n)
    grid = np.linspace(-1.0, 1.0, n)
    i = rng.integers(0, n, 40)
    j = rng.integers(0, n, 40)
    # off-grid points, some outside [-1, 1] (the lookup and scikit-fuzzy both clip)
    x = rng.uniform(-1.2, 1.2, 160)
    y = rng.uniform(-1.2, 1.2, 160)
    xs = np.concatenate([grid[i], x])
    ys = np.concatenate([grid[j], y])
    ref = fuzzy.skfuzzy_infer(rb, xs, ys)
    got = np.asarray(fuzzy.lookup(jnp.asarray(table), jnp.asarray(xs), jnp.asarray(ys)))
    np.testing.assert_allclose(got[:40], ref[:40], atol=1e-9, rtol=0)
    np.testing.assert_allclose(got[:40], table[i, j], atol=1e-12, rtol=0)
    # Bilinear interpolation of the min-max-centroid surface between the nodes of the
    # 81x81 grid (spacing 0.025), measured against scikit-fuzzy at every cell centre,
    # every edge midpoint and 3000 random points per rule base: largest error 0.0356
    # (fpid_kp; 0.0155 for the others), mean error <= 0.0023, on an output range of
    # [-0.889, 0.889]. Asserted with a small margin.
    off = np.abs(got[40:] - ref[40:])
    assert off.max() < 0.04, off.max()
    assert off.mean() < 0.004, off.mean()


def test_lookup_is_exact_for_bilinear_functions_and_clips():
    n = 11
    g = np.linspace(-1, 1, n)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    table = 0.3 + 2.0 * xx - 0.7 * yy + 1.5 * xx * yy  # bilinear: reproduced exactly
    x = np.array([-0.93, -0.1, 0.0, 0.37, 0.999, 1.0])
    y = np.array([0.12, -0.55, 0.0, 0.81, -1.0, 0.3])
    f = 0.3 + 2.0 * x - 0.7 * y + 1.5 * x * y
    np.testing.assert_allclose(fuzzy.lookup(table, x, y), f, atol=1e-12)
    assert float(fuzzy.lookup(table, 5.0, -7.0)) == pytest.approx(table[-1, 0])
    # differentiable under jit
    dfx = jax.jit(jax.grad(lambda a: fuzzy.lookup(jnp.asarray(table), a, 0.2)))(0.33)
    assert float(dfx) == pytest.approx(2.0 + 1.5 * 0.2, abs=1e-9)


def test_rule_tables_have_the_documented_symmetry():
    """FPID gains do not depend on the sign of the error alone; the FSMC switching
    function is odd (a fuzzy sign)."""
    for rb in (fuzzy.FPID_KP, fuzzy.FPID_KI, fuzzy.FPID_KD):
        idx = rb.indices()
        np.testing.assert_array_equal(idx, idx[::-1, ::-1])
    sw = fuzzy.FSMC_SWITCH.indices()
    np.testing.assert_array_equal(sw, -sw[::-1, ::-1])
    s = fuzzy.surface(fuzzy.FSMC_SWITCH)
    np.testing.assert_allclose(s, -s[::-1, ::-1], atol=1e-12)
    assert abs(s[fuzzy.GRID_SIZE // 2, fuzzy.GRID_SIZE // 2]) < 1e-12


def test_rule_base_validation_names_the_row():
    with pytest.raises(ConfigError, match="row NS"):
        fuzzy.RuleBase("bad", "e", "de", "y", tuple(["ZO " * 7] * 2 + ["ZO XX ZO ZO ZO ZO ZO"] + ["ZO " * 7] * 4))
    with pytest.raises(ConfigError, match="6 rows"):
        fuzzy.RuleBase("bad", "e", "de", "y", tuple(["ZO " * 7] * 6))


# ---------------------------------------------------------------------------
# FPID
# ---------------------------------------------------------------------------


def _obs_seq(n, seed=0):
    rng = np.random.default_rng(seed)
    th = np.cumsum(rng.normal(0, 0.01, n))
    return [Obs(t=k * 1e-3, theta=th[k], omega=0.0, p1=0.0, p2=0.0) for k in range(n)]


def test_fpid_without_corrections_is_the_pid():
    rig = get_preset("ehra-rig-v1")
    g = fpid.FPIDGains(kp=300.0, ki=900.0, kd=0.4, dkp=0.0, dki=0.0, dkd=0.0, kpf=0.0, tf=3e-3, u_max=60.0)
    pg = pid.PIDGains(kp=300.0, ki=900.0, kd=0.4, tf=3e-3, u_max=60.0)
    fp, pp = fpid.make_params(rig, g), pid.make_params(rig, pg)
    fs, ps = fpid.init(fp), pid.init(pp)
    step_f, step_p = jax.jit(fpid.step), jax.jit(pid.step)
    sat = 0
    for k, obs in enumerate(_obs_seq(300)):
        ref = Ref(r=0.4 * np.sin(3.0 * k * 1e-3), r1=0.0, r2=0.0, r3=0.0)
        uf, fs = step_f(fs, obs, ref, fp)
        up, ps = step_p(ps, obs, ref, pp)
        assert float(uf) == pytest.approx(float(up), abs=1e-9, rel=1e-12)
        sat += abs(float(up)) >= 60.0
    assert sat > 0  # the saturation / anti-windup branch was exercised


def test_fpid_gains_are_scheduled_within_range_and_symmetric():
    rig = get_preset("ehra-rig-v1")
    p = fpid.make_params(rig, fpid.FPIDGains())
    g = p.gains
    rng = np.random.default_rng(2)
    e = rng.normal(0, 0.05, 200)
    de = rng.normal(0, 2.0, 200)
    kp, ki, kd = (np.asarray(a) for a in fpid.scheduled_gains(e, de, p))
    kpm, kim, kdm = (np.asarray(a) for a in fpid.scheduled_gains(-e, -de, p))
    np.testing.assert_allclose(kp, kpm, atol=1e-9)
    np.testing.assert_allclose(ki, kim, atol=1e-9)
    np.testing.assert_allclose(kd, kdm, atol=1e-9)
    for val, base, d in ((kp, g.kp, g.dkp), (ki, g.ki, g.dki), (kd, g.kd, g.dkd)):
        assert np.all(val >= base - d - 1e-9) and np.all(val <= base + d + 1e-9)
        assert np.ptp(val) > 0.3 * d  # the schedule does move the gains
    # large error with a small rate: high kp; small error with a large rate: low kp
    hi = float(fpid.scheduled_gains(2 * g.e_scale, 0.0, p)[0])
    lo = float(fpid.scheduled_gains(0.0, 2 * g.de_scale, p)[0])
    assert hi > g.kp + 0.8 * g.dkp and lo < g.kp - 0.8 * g.dkp


def test_fpid_gain_errors():
    with pytest.raises(ParameterError, match="dkp"):
        fpid.FPIDGains(kp=100.0, dkp=200.0)
    with pytest.raises(ParameterError, match="e_scale"):
        fpid.FPIDGains(e_scale=0.0)
    with pytest.raises(ConfigError, match="kpp"):
        make_gains(get_controller("fpid"), {"kpp": 1.0})


# ---------------------------------------------------------------------------
# FSMC
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "switching,integral", [("fuzzy", True), ("sign", True), ("sat", True), ("sat", False)]
)
def test_fsmc_enforces_the_reaching_law_on_the_design_model(switching, integral):
    """With exact states (x3 from the pressures, no filter) and a load equal to the
    observer's estimate, the command makes the design model's sliding variable obey
    s' = -eta s - K sw(s) exactly."""
    rig = get_preset("ehra-rig-v1-design")
    m = rig.design()
    g = fsmc.FSMCGains(switching=switching, integral=integral, x3_tf=0.0, u_max=1e6, lam=30.0, eta=40.0)
    p = fsmc.make_params(rig, g)
    g = p.gains  # the rig-resolved gains (the other defaults follow the rig)
    b = m.viscous / m.inertia
    lam = g.lam
    rng = np.random.default_rng(3)
    for _ in range(5):
        th, om, x3 = rng.normal(0, 0.5), rng.normal(0, 1.0), rng.normal(0, 50.0)
        ref = Ref(*(float(v) for v in rng.normal(0, [0.5, 1.0, 5.0, 20.0])))
        z0 = rng.normal(0, 1e-3)
        st = fsmc.FSMCState(
            z=z0, x3=x3, s_prev=rng.normal(0, 10), sd=rng.normal(0, 100), s=0.0,
            q=rng.normal(0, 100), d_hat=rng.normal(0, 100), first=False,
        )
        pc = rig.valves.charge_pressure
        obs = Obs(t=0.0, theta=th, omega=om, p1=pc + x3 / m.scale, p2=pc)
        u, st1 = fsmc.step(st, obs, ref, p)
        u = float(u)
        d = float(st1.d_hat)  # the load the observer estimates at this sample
        assert d == pytest.approx(float(st.q) - p.dt * g.l_d * (x3 - b * om + float(st.d_hat)) + g.l_d * om)
        # the design model under u: derivatives of the states
        dom = x3 - b * om + d
        dx3 = float(m.f(th)) * (m.pump_displacement * u - m.displacement * om - m.k_l * x3)
        e, e1, e2 = ref.r - th, ref.r1 - om, ref.r2 - dom
        de2 = ref.r3 - dx3 + b * dom
        de1 = ref.r2 - dom
        if integral:
            z = z0 + e * p.dt
            s = e2 + 3 * lam * e1 + 3 * lam**2 * e + lam**3 * z
            sdot = de2 + 3 * lam * de1 + 3 * lam**2 * e1 + lam**3 * e
        else:
            s = e2 + 2 * lam * e1 + lam**2 * e
            sdot = de2 + 2 * lam * de1 + lam**2 * e1
        assert float(st1.s) == pytest.approx(s, rel=1e-12, abs=1e-9)
        sw = float(fsmc.switch(st1.s, st1.sd, p))
        assert abs(sw) <= 1.0
        assert sdot == pytest.approx(-g.eta * s - g.k_sw * sw, rel=1e-9, abs=1e-6 * (abs(s) + g.k_sw))


def test_fsmc_first_sample_starts_on_the_surface():
    rig = get_preset("ehra-rig-v1")
    p = fsmc.make_params(rig, fsmc.FSMCGains())
    obs = Obs(t=0.0, theta=0.01, omega=0.2, p1=4.5e6, p2=0.5e6)
    _, st = fsmc.step(fsmc.init(p), obs, Ref(0.0, 1.5, 0.0, -5.0), p)
    assert abs(float(st.s)) < 1e-9 and not bool(st.first)


def test_fsmc_rejects_unknown_switching():
    with pytest.raises(ParameterError, match="switching"):
        fsmc.FSMCGains(switching="tanh")


def test_fsmc_fuzzy_switching_chatters_less_than_sign_at_similar_error():
    """Hifi plant, sensor noise, the study's disturbances, sinusoidal case, 4 s, seed 0.

    Measured (default gains, K = 2000 rad/s^3): sign: rmse 5.37e-3 rad, chatter p99
    15.3 rad/s; fuzzy: rmse 5.73e-3 rad, chatter p99 7.33 rad/s (sat, for comparison:
    5.69e-3 rad, 7.00 rad/s; without any switching term, K = 0: 6.27e-3 rad, 5.43 rad/s,
    the floor set by sensor noise). Asserted: fuzzy chatter below 60 % of sign's, with an RMSE
    within 15 % of sign's.
    """
    out = {}
    for kind in ("sign", "fuzzy"):
        r = simulate(None, "fsmc", "sinusoidal", "paper", plant="hifi", duration=4.0, seed=0,
                     gains={"switching": kind})
        assert r.success
        assert max(r.signals["p1"].max(), r.signals["p2"].max()) < 21e6
        out[kind] = r.metrics
    cs, cf = out["sign"]["chatter_p99_rad_s"], out["fuzzy"]["chatter_p99_rad_s"]
    es, ef = out["sign"]["rmse_rad"], out["fuzzy"]["rmse_rad"]
    assert cf < 0.6 * cs, (cf, cs)
    assert ef < 1.15 * es, (ef, es)


# ---------------------------------------------------------------------------
# closed loop, short runs
# ---------------------------------------------------------------------------


def test_fpid_closed_loop_hifi_and_design():
    r = simulate(None, "fpid", "multistep", "paper", plant="hifi", duration=3.0, seed=0)
    assert r.success
    assert max(r.signals["p1"].max(), r.signals["p2"].max()) < 21e6
    assert r.metrics["rmse_rad"] < 0.2
    rd = simulate("ehra-rig-v1-design", "fpid", "multistep", "paper", plant="design", duration=3.0, seed=0)
    assert rd.success
    assert max(rd.signals["p1"].max(), rd.signals["p2"].max()) < 21e6
