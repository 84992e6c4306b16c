"""Pneumatic cylinder model: a pure numba kernel, independent of PyBullet and of joint geometry.

Each actuator is a double-acting cylinder (chamber 1 cap side, chamber 2 rod side) whose chambers
are fed from the supply and vented to the exhaust through one proportional 3/3 valve each. The gas
state per chamber is its mass m (kg) and internal energy U = m c_v T (J); P = (gamma - 1) U / V
follows from the ideal gas law. The nominal-position valve controller (impedance through a pressure
servo, pneumatics.md section 4) runs at every sub-step. Integration is linearised backward Euler
(Rosenbrock-Euler) on (m, U) per chamber with an analytic 2x2 Jacobian; the valve lag is updated
exactly.

The kernel works in an actuator coordinate `a` (rad for a joint, or m for a linear rig) with the
cylinder length L(a): the caller supplies, for one step, the piston position x (m, 0 = fully
retracted) and dx/dt at the step start, a and da/dt, and r = dL/da. The controller's spring is
K (a_nom - a) - B da/dt in generalised force (N·m for a joint); the returned value is the mean
rod force over the step (N), so the generalised force is r * F.

Arrays: `state` (n, N_STATE), `cyl` (n, N_CYL) rows built by `cylinder_row`, `gas` (N_GAS,) built
by `gas_params`. Everything is float64; the kernel never raises on non-finite input.

Why one long file: it is one compiled kernel. numba's cache notices an edit only to a cached
function's own file and bakes in the column constants (S_*, C_*, GEO_*, G_*) a function reads, so
the cylinder model, the bank kernels that wrap joint geometry around it (see the note above
length_arm) and the builders of the arrays it indexes (gas_params, cylinder_row) stay together.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
from numba import carray, cfunc, njit, types

from demewalk.common.config.pneumatics import PneumaticConfig, critical_pressure_ratio

# State columns, per actuator.
S_MASS1, S_MASS2 = 0, 1  # gas mass (kg)
S_ENERGY1, S_ENERGY2 = 2, 3  # internal energy (J)
S_SPOOL1, S_SPOOL2 = 4, 5  # valve spool positions (-1 exhaust .. +1 supply)
S_NOMINAL = 6  # commanded nominal position, actuator coordinate
S_MODE = 7  # one of the MODE_* values
S_OPEN1, S_OPEN2 = 8, 9  # valve commands in MODE_OPEN_LOOP
S_POSITION = 10  # piston position x at the end of the last step (m), for pressure readout
N_STATE = 11

MODE_ACTIVE = 0.0  # the nominal-position controller drives the valves
MODE_VENT = 1.0  # both valves fully to exhaust
MODE_SEALED = 2.0  # both ports closed, no leakage (for tests and the air spring)
MODE_OPEN_LOOP = 3.0  # valves follow S_OPEN1 / S_OPEN2

# Cylinder parameter columns, per actuator.
C_AREA1, C_AREA2 = 0, 1  # piston areas (m^2)
C_STROKE = 2  # (m)
C_DEAD1, C_DEAD2 = 3, 4  # dead volumes (m^3)
C_BORE = 5  # (m), for the wall area
C_STIFFNESS = 6  # commanded spring, generalised force per unit of a
C_DAMPING = 7  # commanded damping, generalised force per unit of da/dt
C_CDA = 8  # discharge coefficient x full valve area (m^2)
C_COULOMB = 9  # (N)
C_VISCOUS = 10  # (N·s/m)
C_ARM_MIN = 11  # smallest moment arm the controller divides by (m per unit of a)
N_CYL = 12

# Joint geometry columns, per actuator (see worker/actuators.py).
GEO_LEVER = 0  # 1.0 for a planar lever, 0.0 for a linear (ankle) cylinder
GEO_CRANK = 1  # lever: crank length l_a (m); linear: moment arm r (m/rad)
GEO_MOUNT = 2  # lever: fixed-mount distance l_b (m)
GEO_PHASE = 3  # lever: phi0 (rad)
GEO_ZERO = 4  # cylinder length at piston position x = 0 (m)
N_GEO = 5

# Gas and controller parameters.
G_R, G_GAMMA, G_CV, G_CP = 0, 1, 2, 3
G_PS, G_TS, G_SQRT_TS = 4, 5, 6  # supply
G_PATM, G_TATM, G_SQRT_TATM = 7, 8, 9  # exhaust and walls
G_HEAT = 10  # wall heat transfer coefficient (W/m^2 K)
G_LEAK = 11  # valve leakage fraction
G_R_CRIT, G_R_LAM = 12, 13
G_C1, G_C2 = 14, 15  # choked / unchoked flow constants (SI)
G_PHI_LAM = 16  # flow function at G_R_LAM
G_INV_GAMMA = 17
G_BETA, G_KPV = 18, 19  # controller: mean pressure fraction, pressure servo gain
G_TAU_V = 20  # valve time constant (s)
G_V_FRICTION = 21  # tanh velocity scale of Coulomb friction (m/s)
G_M_FLOOR = 22  # gas mass floor per m^3 of chamber (kg/m^3)
# Derived constants, so that the hot loop multiplies instead of dividing.
G_INV_CV, G_INV_GM1 = 23, 24
G_INV_PS, G_INV_PATM = 25, 26
G_K_SUPPLY, G_K_ATM = 27, 28  # P_src / sqrt(T_src)
G_H_SUPPLY, G_H_ATM = 29, 30  # c_p T_src
# The unchoked flow function tabulated against w = sqrt(1 - r), in which it is smooth (it behaves
# like sqrt(1 - r) near r = 1): a pow() per flow would be a third of the kernel's cost.
G_W_LAM, G_INV_DW = 31, 32  # w at the laminar ratio, 1 / table spacing
N_TABLE = 256  # intervals
G_PHI_TABLE = 33  # N_TABLE + 1 values of phi, then N_TABLE + 1 values of dphi/dw
N_GAS = G_PHI_TABLE + 2 * (N_TABLE + 1)


def gas_params(cfg: PneumaticConfig) -> npt.NDArray[np.float64]:
    """Pack the air, valve and controller constants of a config into the kernel's gas vector."""
    g = np.zeros(N_GAS)
    gamma, r_gas = cfg.heat_capacity_ratio, cfg.gas_constant_j_per_kg_k
    cv = r_gas / (gamma - 1.0)
    g[G_R], g[G_GAMMA], g[G_CV], g[G_CP] = r_gas, gamma, cv, cv + r_gas
    g[G_PS], g[G_TS] = cfg.supply_pressure_pa, cfg.supply_temperature_k
    g[G_SQRT_TS] = math.sqrt(cfg.supply_temperature_k)
    g[G_PATM], g[G_TATM] = cfg.atmospheric_pressure_pa, cfg.ambient_temperature_k
    g[G_SQRT_TATM] = math.sqrt(cfg.ambient_temperature_k)
    g[G_HEAT] = cfg.heat_transfer_w_per_m2_k
    g[G_LEAK] = cfg.valve_leakage_fraction
    # The constants follow from gamma and R so that the flow is continuous at the critical ratio.
    g[G_R_CRIT] = critical_pressure_ratio(gamma)
    g[G_R_LAM] = cfg.laminar_pressure_ratio
    g[G_C1] = math.sqrt(gamma / r_gas * (2.0 / (gamma + 1.0)) ** ((gamma + 1.0) / (gamma - 1.0)))
    g[G_C2] = math.sqrt(2.0 * gamma / (r_gas * (gamma - 1.0)))
    g[G_INV_GAMMA] = 1.0 / gamma
    g[G_PHI_LAM] = _unchoked_flow_function(cfg.laminar_pressure_ratio, g)[0]
    g[G_BETA], g[G_KPV] = cfg.mean_pressure_fraction, cfg.pressure_servo_gain
    g[G_TAU_V] = cfg.valve_time_constant_s
    g[G_V_FRICTION] = cfg.friction_velocity_m_per_s
    # A billionth of the density of air: keeps T = U / (m c_v) finite in a drained chamber.
    g[G_M_FLOOR] = 1e-9
    g[G_INV_CV], g[G_INV_GM1] = 1.0 / cv, 1.0 / (gamma - 1.0)
    g[G_INV_PS], g[G_INV_PATM] = 1.0 / g[G_PS], 1.0 / g[G_PATM]
    g[G_K_SUPPLY] = g[G_PS] / g[G_SQRT_TS]
    g[G_K_ATM] = g[G_PATM] / g[G_SQRT_TATM]
    g[G_H_SUPPLY], g[G_H_ATM] = g[G_CP] * g[G_TS], g[G_CP] * g[G_TATM]
    w_lam, w_crit = math.sqrt(1.0 - g[G_R_LAM]), math.sqrt(1.0 - g[G_R_CRIT])
    g[G_W_LAM], g[G_INV_DW] = w_lam, N_TABLE / (w_crit - w_lam)
    for j in range(N_TABLE + 1):
        w = w_lam + (w_crit - w_lam) * j / N_TABLE
        # The end nodes take the unchoked formula's limits, not the neighbouring branches'.
        phi, dphi_dr = _unchoked_flow_function(1.0 - w * w, g)
        g[G_PHI_TABLE + j] = phi
        g[G_PHI_TABLE + N_TABLE + 1 + j] = -2.0 * w * dphi_dr
    return g


def cylinder_row(
    bore_m: float,
    rod_m: float,
    stroke_m: float,
    dead_volume_m3: float,
    valve_cd_area_m2: float,
    stiffness: float,
    damping: float,
    coulomb_friction_n: float,
    viscous_friction_n_s_per_m: float,
    min_arm: float,
) -> npt.NDArray[np.float64]:
    """One actuator's parameter row. Stiffness and damping are in generalised force per unit of
    the actuator coordinate (N·m/rad, N·m·s/rad; N/m, N·s/m for a linear rig with r = 1)."""
    row = np.zeros(N_CYL)
    row[C_AREA1] = math.pi * bore_m**2 / 4.0
    row[C_AREA2] = math.pi * (bore_m**2 - rod_m**2) / 4.0
    row[C_STROKE] = stroke_m
    row[C_DEAD1] = row[C_DEAD2] = dead_volume_m3
    row[C_BORE] = bore_m
    row[C_STIFFNESS], row[C_DAMPING] = stiffness, damping
    row[C_CDA] = valve_cd_area_m2
    row[C_COULOMB], row[C_VISCOUS] = coulomb_friction_n, viscous_friction_n_s_per_m
    row[C_ARM_MIN] = min_arm
    return row


@njit(cache=True, error_model="numpy")
def flow_function_exact(r: float, g: npt.NDArray[np.float64]) -> tuple[float, float]:
    """Orifice flow function phi(r) and dphi/dr at pressure ratio r = P_down/P_up in [0, 1]:
    mdot = Cd A P_up / sqrt(T_up) * phi(r). The reference for the kernel's table."""
    if r <= g[G_R_CRIT]:
        return g[G_C1], 0.0
    if r < g[G_R_LAM]:
        return _unchoked_flow_function(r, g)
    return _laminar_flow_function(r, g)


@njit(cache=True, error_model="numpy")
def _unchoked_flow_function(r: float, g: npt.NDArray[np.float64]) -> tuple[float, float]:
    # phi = C2 sqrt(r^(2/gamma) - r^((gamma+1)/gamma)) = C2 sqrt(t^2 - r t) with t = r^(1/gamma).
    t = r ** g[G_INV_GAMMA]
    s = t * t - r * t
    root = math.sqrt(s)
    inv_g = g[G_INV_GAMMA]
    ds = 2.0 * t * t * inv_g / r - t * (1.0 + inv_g)
    return g[G_C2] * root, g[G_C2] * ds / (2.0 * root)


@njit(cache=True, error_model="numpy")
def flow_function(r: float, g: npt.NDArray[np.float64]) -> tuple[float, float]:
    """phi(r) and dphi/dr as flow_function_exact, the unchoked branch interpolated from the
    table of gas_params (relative error below 1e-5)."""
    if r <= g[G_R_CRIT]:
        return g[G_C1], 0.0
    if r < g[G_R_LAM]:
        # r is finite here (NaN fails both tests above), so the index is safe once clamped.
        w = math.sqrt(1.0 - r)
        f = (w - g[G_W_LAM]) * g[G_INV_DW]
        j = int(f)
        if j < 0:
            j = 0
        elif j > N_TABLE - 1:
            j = N_TABLE - 1
        frac = f - j
        k = G_PHI_TABLE + j
        phi = g[k] + frac * (g[k + 1] - g[k])
        k += N_TABLE + 1
        dphi_dw = g[k] + frac * (g[k + 1] - g[k])
        return phi, -0.5 * dphi_dw / w
    return _laminar_flow_function(r, g)


@njit(cache=True, error_model="numpy")
def _laminar_flow_function(r: float, g: npt.NDArray[np.float64]) -> tuple[float, float]:
    # Laminar branch: linear to zero at r = 1, so that the flow has a finite slope at dP = 0.
    slope = -g[G_PHI_LAM] / (1.0 - g[G_R_LAM])
    phi = slope * (r - 1.0)
    if phi < 0.0:
        phi = 0.0
    return phi, slope


@njit(cache=True, error_model="numpy")
def _chamber_step(
    m: float, u: float, vol: float, vol_rate: float, wall: float,
    cda_sup: float, cda_exh: float, h: float, g: npt.NDArray[np.float64],
) -> tuple[float, float]:
    """One linearised backward-Euler step of a chamber's (m kg, U J) over h s at volume vol m^3
    changing at vol_rate m^3/s, with wall area wall m^2 and effective port areas in m^2."""
    # Written with reciprocals: divisions dominate the cost of this function.
    gm1 = g[G_GAMMA] - 1.0
    inv_v = 1.0 / vol
    inv_m = 1.0 / m
    inv_u = 1.0 / u
    p = gm1 * u * inv_v
    temp = u * inv_m * g[G_INV_CV]
    hw = g[G_HEAT] * wall
    # f = (dm/dt, dU/dt) and its Jacobian J with respect to (m, U).
    fm = 0.0
    fu = -p * vol_rate + hw * (g[G_TATM] - temp)
    jmm = 0.0
    jmu = 0.0
    jum = hw * temp * inv_m
    juu = -gm1 * vol_rate * inv_v - hw * inv_m * g[G_INV_CV]
    for port in range(2):
        if port == 0:
            cda, p_src, inv_p_src, k_src, h_src = (
                cda_sup, g[G_PS], g[G_INV_PS], g[G_K_SUPPLY], g[G_H_SUPPLY])
        else:
            cda, p_src, inv_p_src, k_src, h_src = (
                cda_exh, g[G_PATM], g[G_INV_PATM], g[G_K_ATM], g[G_H_ATM])
        if cda <= 0.0:
            continue
        if p < p_src:
            # Inflow at the source's temperature; depends on U only, through P.
            ratio = p * inv_p_src
            phi, dphi = flow_function(ratio, g)
            k = cda * k_src
            q = k * phi
            # Below the laminar ratio, the chord to the zero of the flow at P = P_src rather than
            # the tangent: the flow goes like sqrt(P_src - P), and its tangent would carry a long
            # step past P_src (an overshoot and a ringing that the chord never gives).
            chord = ratio < g[G_R_LAM]
            dq_dp = -q / (p_src - p) if chord else k * dphi * inv_p_src
            dq_du = dq_dp * gm1 * inv_v
            fm += q
            fu += h_src * q
            jmu += dq_du
            juu += h_src * dq_du
        else:
            # Outflow at the chamber's temperature: q = Cd A P/sqrt(T) phi(P_src/P).
            ratio = p_src * vol * inv_u * g[G_INV_GM1]
            phi, dphi = flow_function(ratio, g)
            big_g = p * math.sqrt(m * g[G_CV] * inv_u)
            q = cda * big_g * phi
            # q(P, T) = Cd A P / sqrt(T) phi(P_src / P): the P-dependence at fixed T again by the
            # chord to P = P_src (see the inflow), the T-dependence -q / (2 T) exactly.
            chord = ratio < g[G_R_LAM]
            dq_dp = q / (p - p_src) if chord else cda * big_g * (phi - dphi * ratio) / p
            dq_dm = 0.5 * q * inv_m
            dq_du = dq_dp * gm1 * inv_v - 0.5 * q * inv_u
            e = g[G_GAMMA] * u * inv_m  # c_p T
            fm -= q
            fu -= e * q
            jmm -= dq_dm
            jmu -= dq_du
            jum += e * (q * inv_m - dq_dm)
            juu -= e * (q * inv_u + dq_du)
    # Solve (I - h J) d = h f.
    a11 = 1.0 - h * jmm
    a12 = -h * jmu
    a21 = -h * jum
    a22 = 1.0 - h * juu
    inv_det = h / (a11 * a22 - a12 * a21)
    m_new = m + (a22 * fm - a12 * fu) * inv_det
    u_new = u + (a11 * fu - a21 * fm) * inv_det
    # Floors keep T finite in a drained chamber; written as `<` so that NaN propagates.
    m_floor = g[G_M_FLOOR] * vol
    if m_new < m_floor:
        m_new = m_floor
    u_floor = m_floor * g[G_CV]
    if u_new < u_floor:
        u_new = u_floor
    return m_new, u_new


@njit(cache=True, error_model="numpy")
def pressure_targets(
    force: float, area1: float, area2: float, g: npt.NDArray[np.float64]
) -> tuple[float, float]:
    """Gauge pressures (Pa) the controller asks of chambers 1 and 2 for a rod force (N)."""
    dps = g[G_PS] - g[G_PATM]
    pbar = g[G_BETA] * dps * 0.5 * (area1 + area2)
    p1 = (pbar + 0.5 * force) / area1
    p2 = (pbar - 0.5 * force) / area2
    p1 = min(max(p1, 0.0), dps)
    p2 = min(max(p2, 0.0), dps)
    return p1, p2


@njit(cache=True, error_model="numpy")
def hold_state(
    state: npt.NDArray[np.float64], cyl: npt.NDArray[np.float64], g: npt.NDArray[np.float64],
    i: int, x: float, a: float, arm: float, a_nom: float,
) -> None:
    """Set actuator i, at piston position x m and coordinate a, to the pressures the controller
    holds for nominal position a_nom with zero load, at ambient temperature, valves at rest."""
    c = cyl[i]
    xc = min(max(x, 0.0), c[C_STROKE])
    arm_c = max(arm, c[C_ARM_MIN])
    p1, p2 = pressure_targets(c[C_STIFFNESS] * (a_nom - a) / arm_c, c[C_AREA1], c[C_AREA2], g)
    v1 = c[C_DEAD1] + c[C_AREA1] * xc
    v2 = c[C_DEAD2] + c[C_AREA2] * (c[C_STROKE] - xc)
    gm1 = g[G_GAMMA] - 1.0
    rt = g[G_R] * g[G_TATM]
    state[i, S_MASS1] = (g[G_PATM] + p1) * v1 / rt
    state[i, S_MASS2] = (g[G_PATM] + p2) * v2 / rt
    state[i, S_ENERGY1] = (g[G_PATM] + p1) * v1 / gm1
    state[i, S_ENERGY2] = (g[G_PATM] + p2) * v2 / gm1
    state[i, S_SPOOL1] = 0.0
    state[i, S_SPOOL2] = 0.0
    state[i, S_NOMINAL] = a_nom
    state[i, S_MODE] = MODE_ACTIVE
    state[i, S_OPEN1] = 0.0
    state[i, S_OPEN2] = 0.0
    state[i, S_POSITION] = x


@njit(cache=True, error_model="numpy")
def advance(
    state: npt.NDArray[np.float64],
    cyl: npt.NDArray[np.float64],
    g: npt.NDArray[np.float64],
    x0: npt.NDArray[np.float64],
    a0: npt.NDArray[np.float64],
    a_rate: npt.NDArray[np.float64],
    arm: npt.NDArray[np.float64],
    dt: float,
    n_sub: int,
    force_out: npt.NDArray[np.float64],
) -> None:
    """Advance every actuator's gas and valves by dt s in n_sub sub-steps.

    Per actuator i: piston position x0[i] (m) and coordinate a0[i] at the step start, coordinate
    rate a_rate[i], moment arm arm[i] = dL/da (so dx/dt = arm * a_rate, held over the step).
    Writes the mean rod force over the step (N) into force_out[i].
    """
    h = dt / n_sub
    gm1 = g[G_GAMMA] - 1.0
    patm = g[G_PATM]
    dps = g[G_PS] - g[G_PATM]
    gain = g[G_KPV] / dps
    pbar = g[G_BETA] * dps
    alpha = 1.0 - math.exp(-h / g[G_TAU_V])
    # Mean of the exponential valve response over a sub-step, as a fraction of its initial error.
    lag_mean = g[G_TAU_V] * alpha / h
    leak = g[G_LEAK]
    for i in range(state.shape[0]):
        c = cyl[i]
        area1, area2, stroke = c[C_AREA1], c[C_AREA2], c[C_STROKE]
        dead1, dead2, bore = c[C_DEAD1], c[C_DEAD2], c[C_BORE]
        cda = c[C_CDA]
        inv_a1, inv_a2 = 1.0 / area1, 1.0 / area2
        xdot = arm[i] * a_rate[i]
        inv_arm = 1.0 / max(arm[i], c[C_ARM_MIN])
        mode = state[i, S_MODE]
        m1, m2 = state[i, S_MASS1], state[i, S_MASS2]
        u1, u2 = state[i, S_ENERGY1], state[i, S_ENERGY2]
        s1, s2 = state[i, S_SPOOL1], state[i, S_SPOOL2]
        a_nom = state[i, S_NOMINAL]
        friction = c[C_COULOMB] * math.tanh(xdot / g[G_V_FRICTION]) + c[C_VISCOUS] * xdot
        offset = patm * (area1 - area2) + friction
        mean_force = pbar * 0.5 * (area1 + area2)
        # Pressures and force at the step start.
        x = min(max(x0[i], 0.0), stroke)
        p1 = gm1 * u1 / (dead1 + area1 * x)
        p2 = gm1 * u2 / (dead2 + area2 * (stroke - x))
        force = p1 * area1 - p2 * area2 - offset
        force_sum = 0.5 * force
        for k in range(n_sub):
            # Valve commands from the state at the sub-step start.
            if mode == MODE_ACTIVE:
                a = a0[i] + a_rate[i] * (k * h)
                f_star = (c[C_STIFFNESS] * (a_nom - a) - c[C_DAMPING] * a_rate[i]) * inv_arm
                # The pressure targets of pressure_targets(), inlined with reciprocals.
                t1 = min(max((mean_force + 0.5 * f_star) * inv_a1, 0.0), dps)
                t2 = min(max((mean_force - 0.5 * f_star) * inv_a2, 0.0), dps)
                cmd1 = min(max(gain * (t1 - (p1 - patm)), -1.0), 1.0)
                cmd2 = min(max(gain * (t2 - (p2 - patm)), -1.0), 1.0)
            elif mode == MODE_VENT:
                cmd1 = -1.0
                cmd2 = -1.0
            elif mode == MODE_OPEN_LOOP:
                cmd1 = state[i, S_OPEN1]
                cmd2 = state[i, S_OPEN2]
            else:
                cmd1 = 0.0
                cmd2 = 0.0
            mean1 = cmd1 + (s1 - cmd1) * lag_mean
            mean2 = cmd2 + (s2 - cmd2) * lag_mean
            s1 += alpha * (cmd1 - s1)
            s2 += alpha * (cmd2 - s2)
            if mode == MODE_SEALED:
                sup1 = exh1 = sup2 = exh2 = 0.0
            else:
                sup1 = cda * (max(mean1, 0.0) + leak)
                exh1 = cda * (max(-mean1, 0.0) + leak)
                sup2 = cda * (max(mean2, 0.0) + leak)
                exh2 = cda * (max(-mean2, 0.0) + leak)
            # Volumes at the sub-step midpoint; at an end stop the piston does not move.
            xm = x0[i] + xdot * ((k + 0.5) * h)
            rate = xdot
            if xm <= 0.0:
                xm = 0.0
                rate = 0.0
            elif xm >= stroke:
                xm = stroke
                rate = 0.0
            v1 = dead1 + area1 * xm
            v2 = dead2 + area2 * (stroke - xm)
            wall1 = 2.0 * area1 + math.pi * bore * v1 * inv_a1
            wall2 = 2.0 * area1 + math.pi * bore * v2 * inv_a2
            m1, u1 = _chamber_step(m1, u1, v1, area1 * rate, wall1, sup1, exh1, h, g)
            m2, u2 = _chamber_step(m2, u2, v2, -area2 * rate, wall2, sup2, exh2, h, g)
            # Pressures and force at the sub-step end.
            x = min(max(x0[i] + xdot * ((k + 1) * h), 0.0), stroke)
            p1 = gm1 * u1 / (dead1 + area1 * x)
            p2 = gm1 * u2 / (dead2 + area2 * (stroke - x))
            force = p1 * area1 - p2 * area2 - offset
            force_sum += force if k < n_sub - 1 else 0.5 * force
        state[i, S_MASS1], state[i, S_MASS2] = m1, m2
        state[i, S_ENERGY1], state[i, S_ENERGY2] = u1, u2
        state[i, S_SPOOL1], state[i, S_SPOOL2] = s1, s2
        state[i, S_POSITION] = x0[i] + xdot * dt
        force_out[i] = force_sum / n_sub


@njit(cache=True, error_model="numpy")
def chamber_pressures(
    state: npt.NDArray[np.float64], cyl: npt.NDArray[np.float64], g: npt.NDArray[np.float64],
    out: npt.NDArray[np.float64],
) -> None:
    """Absolute chamber pressures (Pa) at the stored piston positions, into out (n, 2)."""
    gm1 = g[G_GAMMA] - 1.0
    for i in range(state.shape[0]):
        c = cyl[i]
        x = min(max(state[i, S_POSITION], 0.0), c[C_STROKE])
        out[i, 0] = gm1 * state[i, S_ENERGY1] / (c[C_DEAD1] + c[C_AREA1] * x)
        out[i, 1] = gm1 * state[i, S_ENERGY2] / (c[C_DEAD2] + c[C_AREA2] * (c[C_STROKE] - x))


# Bank kernels: the joint geometry around the cylinder model. They live in this file, not in
# worker/actuators.py, because numba's cache only notices edits to a cached function's own file:
# a caller cached elsewhere would keep running a stale copy of advance().


@njit(cache=True, error_model="numpy")
def length_arm(geo: npt.NDArray[np.float64], a: float) -> tuple[float, float]:
    """Cylinder length L (m) and moment arm dL/da (m/rad) at actuator coordinate a (rad)."""
    if geo[GEO_LEVER] > 0.5:
        la, lb = geo[GEO_CRANK], geo[GEO_MOUNT]
        ang = geo[GEO_PHASE] + a
        length = math.sqrt(la * la + lb * lb - 2.0 * la * lb * math.cos(ang))
        return length, la * lb * math.sin(ang) / length
    return geo[GEO_CRANK] * a, geo[GEO_CRANK]


@njit(cache=True, error_model="numpy")
def positions_arms(
    geo: npt.NDArray[np.float64], idx: npt.NDArray[np.int64], coef: npt.NDArray[np.float64],
    q: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Piston positions x (m) and moment arms dL/da (m/rad) of every actuator at joint angles q."""
    n = geo.shape[0]
    x = np.empty(n)
    arm = np.empty(n)
    for i in range(n):
        a = coef[i, 0] * q[idx[i, 0]] + coef[i, 1] * q[idx[i, 1]]
        length, arm[i] = length_arm(geo[i], a)
        x[i] = length - geo[i, GEO_ZERO]
    return x, arm


@njit(cache=True, error_model="numpy")
def bank_reset(
    state: npt.NDArray[np.float64], cyl: npt.NDArray[np.float64], geo: npt.NDArray[np.float64],
    g: npt.NDArray[np.float64], idx: npt.NDArray[np.int64], coef: npt.NDArray[np.float64],
    q: npt.NDArray[np.float64], a_nom: npt.NDArray[np.float64],
) -> None:
    """hold_state() for every actuator at joint angles q (rad), nominal positions a_nom."""
    for i in range(state.shape[0]):
        a = coef[i, 0] * q[idx[i, 0]] + coef[i, 1] * q[idx[i, 1]]
        length, arm = length_arm(geo[i], a)
        hold_state(state, cyl, g, i, length - geo[i, GEO_ZERO], a, arm, a_nom[i])


@njit(cache=True, error_model="numpy")
def bank_step(
    state: npt.NDArray[np.float64], cyl: npt.NDArray[np.float64], geo: npt.NDArray[np.float64],
    g: npt.NDArray[np.float64], idx: npt.NDArray[np.int64], coef: npt.NDArray[np.float64],
    work: npt.NDArray[np.float64], q: npt.NDArray[np.float64], qdot: npt.NDArray[np.float64],
    dt: float, n_sub: int,
) -> npt.NDArray[np.float64]:
    """One physics step of dt s for all actuators; returns the mean joint torques (N·m)."""
    x0, a0, rate, arm, force = work[0], work[1], work[2], work[3], work[4]
    n = state.shape[0]
    for i in range(n):
        j0, j1 = idx[i, 0], idx[i, 1]
        c0, c1 = coef[i, 0], coef[i, 1]
        a = c0 * q[j0] + c1 * q[j1]
        ad = c0 * qdot[j0] + c1 * qdot[j1]
        # Linearise L about the mid-step angle: second-order in dt, one trig call per step.
        length, r = length_arm(geo[i], a + 0.5 * dt * ad)
        x0[i] = length - geo[i, GEO_ZERO] - 0.5 * dt * r * ad
        a0[i], rate[i], arm[i] = a, ad, r
    advance(state, cyl, g, x0, a0, rate, arm, dt, n_sub, force)
    tau = np.zeros(q.shape[0])
    for i in range(n):
        gen = arm[i] * force[i]
        tau[idx[i, 0]] += coef[i, 0] * gen
        tau[idx[i, 1]] += coef[i, 1] * gen
    return tau



#: The C signature of bank_step_c: pointers to state, cyl, geo, gas, idx, coef, work, q, qdot and the
#: torque output, then the number of actuators, of joints, dt (s) and the number of sub-steps.
BANK_STEP_C_SIG = types.void(
    *[types.CPointer(types.int64 if k == 4 else types.float64) for k in range(10)],
    types.int64, types.int64, types.float64, types.int64,
)


@cfunc(BANK_STEP_C_SIG, cache=True, error_model="numpy")
def bank_step_c(
    state_p: Any, cyl_p: Any, geo_p: Any, gas_p: Any, idx_p: Any, coef_p: Any, work_p: Any,
    q_p: Any, qdot_p: Any, tau_p: Any, n: int, n_joints: int, dt: float, n_sub: int,
) -> None:
    """bank_step() behind a C function pointer, writing the torques (N·m) to tau_p. Compiled code
    elsewhere (worker/native_loop.py) calls it by address rather than inlining the kernel, so that
    numba's cache of that code can never hold a stale copy of this file's kernel."""
    tau = bank_step(
        carray(state_p, (n, N_STATE)), carray(cyl_p, (n, N_CYL)), carray(geo_p, (n, N_GEO)),
        carray(gas_p, (N_GAS,)), carray(idx_p, (n, 2)), carray(coef_p, (n, 2)), carray(work_p, (5, n)),
        carray(q_p, (n_joints,)), carray(qdot_p, (n_joints,)), dt, n_sub,
    )
    out = carray(tau_p, (n_joints,))
    for j in range(n_joints):
        out[j] = tau[j]


@njit(cache=True, error_model="numpy")
def run_steps(
    state: npt.NDArray[np.float64], cyl: npt.NDArray[np.float64], geo: npt.NDArray[np.float64],
    g: npt.NDArray[np.float64], idx: npt.NDArray[np.int64], coef: npt.NDArray[np.float64],
    work: npt.NDArray[np.float64], qs: npt.NDArray[np.float64], qdots: npt.NDArray[np.float64],
    start: int, count: int, dt: float, n_sub: int,
) -> float:
    """bank_step() along rows start .. start+count of a joint trajectory (for benchmarks)."""
    acc = 0.0
    for k in range(start, start + count):
        tau = bank_step(state, cyl, geo, g, idx, coef, work, qs[k], qdots[k], dt, n_sub)
        acc += tau[0]
    return acc
