"""The cylinder kernel on a 1-DOF rig: the sanity list of pneumatics.md section 6.

The rig is the notes' prototype: one 25 mm cylinder driving a 5 kg mass along its own axis, so the
actuator coordinate is the piston position (m) and the moment arm is 1. The mass is integrated
here with semi-implicit Euler at the physics step, as PyBullet does, from the kernel's mean force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from demewalk.common.config import PneumaticConfig
from demewalk.worker import pneumatics as pn

STROKE_M = 0.075
MASS_KG = 5.0
K_N_PER_M = 20_000.0
B_N_S_PER_M = 300.0
# The notes' prototype valve (4 ms) and friction (8 N, 20 N·s/m).
RIG_CFG = PneumaticConfig(valve_time_constant_s=0.004)


def rig_cylinder(cfg: PneumaticConfig = RIG_CFG) -> npt.NDArray[np.float64]:
    row = pn.cylinder_row(
        bore_m=0.025, rod_m=0.008, stroke_m=STROKE_M, dead_volume_m3=cfg.dead_volume_m3,
        valve_cd_area_m2=7e-6, stiffness=K_N_PER_M, damping=B_N_S_PER_M,
        coulomb_friction_n=8.0, viscous_friction_n_s_per_m=20.0, min_arm=1.0,
    )
    return row[None, :].copy()


@dataclass
class Rig:
    """One cylinder and a mass; x is the piston position (m), v its velocity (m/s)."""

    cfg: PneumaticConfig = RIG_CFG
    dt: float = 0.001
    n_sub: int = 4
    x: float = 0.5 * STROKE_M
    v: float = 0.0
    state: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((1, pn.N_STATE)))

    def __post_init__(self) -> None:
        self.cyl = rig_cylinder(self.cfg)
        self.gas = pn.gas_params(self.cfg)
        self.hold(self.x)

    def hold(self, x: float, x_nom: float | None = None) -> None:
        """Piston at rest at x with the pressures the controller holds for x_nom (default x)."""
        self.x, self.v = x, 0.0
        pn.hold_state(self.state, self.cyl, self.gas, 0, x, x, 1.0, x if x_nom is None else x_nom)

    def command(self, x_nom: float) -> None:
        self.state[0, pn.S_NOMINAL] = x_nom

    def step(self, load_n: float = 0.0, fixed: bool = False, xdot: float | None = None) -> float:
        """One physics step; the mass moves unless fixed, or follows xdot when given. Returns F."""
        v = self.v if xdot is None else xdot
        force = np.zeros(1)
        pn.advance(self.state, self.cyl, self.gas, np.array([self.x]), np.array([self.x]),
                   np.array([v]), np.ones(1), self.dt, self.n_sub, force)
        if xdot is not None:
            self.v = xdot
            self.x += self.dt * xdot
        elif not fixed:
            self.v += self.dt * (force[0] + load_n) / MASS_KG
            self.x += self.dt * self.v
        return float(force[0])

    def run(self, seconds: float, **kw: float) -> dict[str, npt.NDArray[np.float64]]:
        """Step for a while, recording position, force, pressures, temperatures and masses."""
        n = round(seconds / self.dt)
        out = {k: np.empty(n) for k in ("x", "f")}
        out.update({k: np.empty((n, 2)) for k in ("p", "t", "m")})
        p = np.empty((1, 2))
        for k in range(n):
            out["f"][k] = self.step(**kw)
            out["x"][k] = self.x
            pn.chamber_pressures(self.state, self.cyl, self.gas, p)
            out["p"][k] = p[0]
            out["m"][k] = self.state[0, [pn.S_MASS1, pn.S_MASS2]]
            out["t"][k] = self.state[0, [pn.S_ENERGY1, pn.S_ENERGY2]] / (
                out["m"][k] * self.gas[pn.G_CV])
        return out


def step_response(n_sub: int = 4, dt: float = 0.001) -> npt.NDArray[np.float64]:
    rig = Rig(dt=dt, n_sub=n_sub, x=0.3 * STROKE_M)
    rig.command(0.7 * STROKE_M)
    return rig.run(1.0)["x"]


def test_step_response_rises_in_band_and_settles_exactly() -> None:
    x = step_response()
    y = (x - 0.3 * STROKE_M) / (0.4 * STROKE_M)
    rise_s = (np.argmax(y > 0.9) - np.argmax(y > 0.1)) * 0.001
    assert 0.015 <= rise_s <= 0.060
    assert y.max() - 1.0 < 0.3
    assert abs(x[-1] - 0.7 * STROKE_M) < 5e-5
    assert np.ptp(x[-100:]) < 1e-5


def test_static_stiffness_matches_the_commanded_spring() -> None:
    x_nom = 0.5 * STROKE_M
    loads = np.array([-100.0, -50.0, 50.0, 100.0])
    shifts = []
    for load in loads:
        rig = Rig(x=x_nom)
        rig.run(1.5, load_n=float(load))
        shifts.append(rig.x - x_nom)
    k = np.polyfit(np.array(shifts), loads, 1)[0]
    assert k == pytest.approx(K_N_PER_M, rel=0.05)
    for load, dx in zip(loads, shifts, strict=True):
        assert load / dx == pytest.approx(K_N_PER_M, rel=0.05)


def test_sealed_air_spring_matches_gamma_p_a2_over_v() -> None:
    cfg = RIG_CFG.model_copy(update={"heat_transfer_w_per_m2_k": 0.0})
    rig = Rig(cfg=cfg, x=0.4 * STROKE_M)
    rig.state[0, pn.S_MODE] = pn.MODE_SEALED
    p = np.empty((1, 2))
    pn.chamber_pressures(rig.state, rig.cyl, rig.gas, p)
    a1, a2 = rig.cyl[0, pn.C_AREA1], rig.cyl[0, pn.C_AREA2]
    v1 = cfg.dead_volume_m3 + a1 * rig.x
    v2 = cfg.dead_volume_m3 + a2 * (STROKE_M - rig.x)
    predicted = cfg.heat_capacity_ratio * (p[0, 0] * a1**2 / v1 + p[0, 1] * a2**2 / v2)
    # Push the piston 0.1 mm in 20 ms and back, slowly enough for friction to be negligible.
    f0 = rig.step(xdot=0.0)
    for _ in range(20):
        rig.step(xdot=0.005)
    f1 = rig.step(xdot=0.0)
    measured = -(f1 - f0) / 1e-4
    assert measured == pytest.approx(predicted, rel=0.01)
    assert 10e3 < predicted < 15e3  # the notes' 12.5 kN/m, near mid-stroke


def test_pressures_stay_between_atmosphere_and_supply_during_moves() -> None:
    # The notes' moves. Longer, faster ones may compress a chamber past P_s while the mass brakes
    # (0.2 -> 0.8 S reaches 7.26 bar, converged in the sub-step): physical, so P is never clipped.
    rig = Rig(x=0.3 * STROKE_M)
    ps = []
    for target in (0.7, 0.3, 0.7, 0.3):
        rig.command(target * STROKE_M)
        ps.append(rig.run(0.4)["p"])
    p = np.concatenate(ps)
    assert p.min() >= RIG_CFG.atmospheric_pressure_pa
    assert p.max() <= RIG_CFG.supply_pressure_pa
    # The moves actually use the range (the notes' prototype: 1.6-6.9 bar).
    assert p.min() < 2.5e5 and p.max() > 6.0e5


def test_fast_fill_heats_and_temperature_decays_with_m_cv_over_h_aw() -> None:
    cfg = RIG_CFG
    rig = Rig(x=0.5 * STROKE_M)
    # Drain chamber 1 to the atmosphere, then fill it from the supply as fast as the valve allows.
    rig.state[0, pn.S_MODE] = pn.MODE_OPEN_LOOP
    rig.state[0, pn.S_OPEN1], rig.state[0, pn.S_OPEN2] = -1.0, 0.0
    rig.run(1.0, fixed=True)
    rig.state[0, pn.S_OPEN1] = 1.0
    fill = rig.run(0.05, fixed=True)
    assert fill["t"][:, 0].max() > 360.0
    rig.state[0, pn.S_MODE] = pn.MODE_SEALED
    decay = rig.run(2.0, fixed=True)
    t = np.arange(1, len(decay["t"]) + 1) * rig.dt
    excess = decay["t"][:, 0] - cfg.ambient_temperature_k
    tau_fit = -1.0 / np.polyfit(t, np.log(excess), 1)[0]
    area1 = rig.cyl[0, pn.C_AREA1]
    v1 = cfg.dead_volume_m3 + area1 * rig.x
    wall = 2.0 * area1 + math.pi * 0.025 * v1 / area1
    tau = decay["m"][0, 0] * rig.gas[pn.G_CV] / (cfg.heat_transfer_w_per_m2_k * wall)
    assert tau_fit == pytest.approx(tau, rel=0.02)
    assert 0.3 < tau < 1.5  # the notes' 0.74 s


def test_sealed_adiabatic_chambers_conserve_mass_and_p_v_gamma() -> None:
    cfg = RIG_CFG.model_copy(update={"heat_transfer_w_per_m2_k": 0.0})
    rig = Rig(cfg=cfg, x=0.5 * STROKE_M)
    rig.state[0, pn.S_MODE] = pn.MODE_SEALED
    m0 = rig.state[0, [pn.S_MASS1, pn.S_MASS2]].copy()
    gamma = cfg.heat_capacity_ratio
    a1, a2 = rig.cyl[0, pn.C_AREA1], rig.cyl[0, pn.C_AREA2]

    def pv_gamma() -> npt.NDArray[np.float64]:
        p = np.empty((1, 2))
        pn.chamber_pressures(rig.state, rig.cyl, rig.gas, p)
        v1 = cfg.dead_volume_m3 + a1 * rig.x
        v2 = cfg.dead_volume_m3 + a2 * (STROKE_M - rig.x)
        return p[0] * np.array([v1, v2]) ** gamma

    start = pv_gamma()
    worst = 0.0
    for k in range(1000):  # +-20 mm at 1 Hz
        rig.step(xdot=0.02 * 2 * math.pi * math.cos(2 * math.pi * k * rig.dt))
        worst = max(worst, float(np.max(np.abs(pv_gamma() / start - 1.0))))
    assert np.array_equal(rig.state[0, [pn.S_MASS1, pn.S_MASS2]], m0)
    assert worst < 2e-3


def test_a_finer_substep_converges_to_the_reference() -> None:
    reference = step_response(n_sub=50)  # 0.02 ms
    coarse = step_response(n_sub=4)  # 0.25 ms
    assert np.max(np.abs(coarse - reference)) < 2e-4
    # And the default at 2 ms physics (0.5 ms sub-steps) stays close to its own fine reference.
    assert np.max(np.abs(step_response(4, 0.002) - step_response(100, 0.002))) < 1e-3


def test_open_supply_into_a_small_volume_converges_to_supply_pressure_at_1ms() -> None:
    # The stiff case of the notes: explicit Euler at 1 ms overshoots to 8.6 bar here.
    rig = Rig(n_sub=1, x=0.0)
    rig.state[0, pn.S_MODE] = pn.MODE_OPEN_LOOP
    rig.state[0, pn.S_OPEN1], rig.state[0, pn.S_OPEN2] = 1.0, 0.0
    p = rig.run(0.3, fixed=True)["p"][:, 0]
    assert p.max() <= RIG_CFG.supply_pressure_pa * (1 + 1e-6)
    assert np.all(np.diff(p) >= -1e-6 * RIG_CFG.supply_pressure_pa)
    assert p[-1] == pytest.approx(RIG_CFG.supply_pressure_pa, abs=500.0)


def test_flow_table_matches_the_exact_flow_function() -> None:
    g = pn.gas_params(PneumaticConfig())
    r_crit, r_lam = g[pn.G_R_CRIT], g[pn.G_R_LAM]
    for r in np.linspace(r_crit + 1e-9, r_lam - 1e-9, 3001):
        phi, dphi = pn.flow_function(r, g)
        phi_x, dphi_x = pn.flow_function_exact(r, g)
        assert phi == pytest.approx(phi_x, rel=2e-5)
        assert dphi == pytest.approx(dphi_x, rel=1e-2, abs=1e-3)


def test_flow_function_is_continuous_and_zero_at_equal_pressures() -> None:
    g = pn.gas_params(PneumaticConfig())
    for r0 in (g[pn.G_R_CRIT], g[pn.G_R_LAM]):
        below = pn.flow_function(r0 * (1 - 1e-12), g)[0]
        above = pn.flow_function(r0 * (1 + 1e-12), g)[0]
        assert below == pytest.approx(above, rel=1e-5)
    assert pn.flow_function(1.0, g)[0] == 0.0
    assert pn.flow_function(0.1, g)[0] == pytest.approx(0.0404, rel=1e-3)  # choked, C1


def test_same_inputs_give_bit_identical_results() -> None:
    assert np.array_equal(step_response(), step_response())


def test_non_finite_inputs_do_not_raise() -> None:
    rig = Rig()
    force = np.zeros(1)
    for bad in (math.nan, math.inf, -math.inf):
        arr = np.array([bad])
        pn.advance(rig.state, rig.cyl, rig.gas, arr, arr, arr, np.ones(1), 0.001, 4, force)
    rig.state[:] = math.nan
    pn.advance(rig.state, rig.cyl, rig.gas, np.zeros(1), np.zeros(1), np.zeros(1), np.ones(1),
               0.001, 4, force)
    assert np.isnan(force[0])


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-0.05, 0.15),
    v=st.floats(-3.0, 3.0),
    x_nom=st.floats(-0.05, 0.15),
    mode=st.sampled_from([pn.MODE_ACTIVE, pn.MODE_VENT, pn.MODE_SEALED, pn.MODE_OPEN_LOOP]),
    valve=st.floats(-1.0, 1.0),
)
def test_any_finite_motion_keeps_the_gas_finite_and_positive(
    x: float, v: float, x_nom: float, mode: float, valve: float
) -> None:
    """Within or beyond the end stops, at any speed and in any valve mode."""
    rig = Rig(x=min(max(x, 0.0), STROKE_M))
    rig.x = x
    rig.command(x_nom)
    rig.state[0, pn.S_MODE] = mode
    rig.state[0, pn.S_OPEN1], rig.state[0, pn.S_OPEN2] = valve, -valve
    forces = [rig.step(xdot=v) for _ in range(30)]
    gas = rig.state[0, [pn.S_MASS1, pn.S_MASS2, pn.S_ENERGY1, pn.S_ENERGY2]]
    assert np.all(np.isfinite(forces))
    assert np.all(gas > 0.0)
    assert np.all(np.abs(rig.state[0, [pn.S_SPOOL1, pn.S_SPOOL2]]) <= 1.0)
