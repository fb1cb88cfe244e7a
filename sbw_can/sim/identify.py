"""Parameter identification of eq. (1)-(4) from fault-free driving (`sbw-can identify`).

Two stages, each on what it can see:

1. Lateral: the bicycle model of eq. (1)-(2), driven by the measured steer angle at the
   measured speed, predicts the yaw rate (output error: a simulation, not one step). The
   axle cornering stiffnesses C_af, C_ar (and, where the steer angle is the handwheel's
   over an assumed ratio, that ratio) are fit by nonlinear least squares, each log with
   its own steer-angle offset: a relative sensor's zero; in the linear model a gyro's bias
   has the same steady effect, so one offset stands for both. Mass, axle distances and
   yaw inertia are held from the parameter file.
2. Steering: eq. (3)-(4)'s torque balance J_w delta'' + b_w delta' + C_3 alpha + F_c sgn
   = k i + r_c tau_d, alpha = delta - beta - a r / V with beta from stage 1, is linear in
   (J_w, b_w, C_3, k), Coulomb friction F_c (a nuisance the design model leaves out) and
   a constant per log (a torque sensor's zero, and the share of the angle offset stage 1
   could not tell from a gyro's bias). Every signal passes the same state-variable
   filter w^4 / (s + w)^4 (its s and s^2 versions for the derivatives), which keeps the
   equation and spares a double difference of a noisy angle. Without the driver's torque
   the balance has no scale: k (torque per ampere) is held from the file.

Intervals (95 %) take the wider of two standard errors: a Newey-West covariance (the
residuals of a model fit to a real plant are coloured; plain least squares would
understate the spread by their correlation time over the step) and a leave-one-log-out
jackknife, which also sees how the estimates move with the manoeuvre and speed, the model
error a single log's noise does not show; beside it, in the torque balance, what the
estimates move by between filter corners and with a held value 30 % off; and the
estimator's own error measured on the truth plants (FLOOR_*). A parameter is not excited, warned of and held
at the file's value, when its interval is wider than half its value or, in the torque
balance, its term's rms is less than EXCITED of the largest term's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.optimize
import scipy.signal
from numba import njit

from sbw_can.sim.params import VehicleParams

SUBSTEPS = 4


@njit(cache=True)
def _bicycle_yaw(Caf, Car, m, Iz, a, b, g, delta, V, d0, T, r_meas, r_out, beta_out):
    """Yaw rate and sideslip of eq. (1)-(2) driven by g (delta - d0) at the speeds V,
    trapezoidal steps of T / SUBSTEPS (one of T would warp the model's modes by (w T)^2 / 12,
    0.1 % at 15 rad/s, as much as a log's noise leaves); the state starts at its steady state.
    With r_meas (else empty) each step starts from the measured yaw rate: r_out[k] is then
    the one-step prediction of r[k] from r[k-1], beta running on."""
    n = delta.shape[0]
    C0, C1, C2 = Caf + Car, Car * b - Caf * a, Caf * a * a + Car * b * b
    beta = 0.0
    r = 0.0
    for k in range(n):
        v = V[k]
        a11, a12, b1 = -C0 / (m * v), -1.0 + C1 / (m * v * v), Caf / (m * v)
        a21, a22, b2 = C1 / Iz, -C2 / (Iz * v), a * Caf / Iz
        u = g * (delta[k] - d0)
        if k == 0:  # steady state: A x = -B u
            det = a11 * a22 - a12 * a21
            beta = (-b1 * u * a22 + a12 * b2 * u) / det
            r = (-a11 * b2 * u + a21 * b1 * u) / det
        r_out[k] = r
        beta_out[k] = beta
        if r_meas.shape[0] == n:
            r = r_meas[k]
        u1 = g * (delta[min(k + 1, n - 1)] - d0)
        h = 0.5 * T / SUBSTEPS
        m11, m12, m21, m22 = 1.0 - h * a11, -h * a12, -h * a21, 1.0 - h * a22
        det = m11 * m22 - m12 * m21
        for j in range(SUBSTEPS):  # the angle linear between samples
            ua = u + (u1 - u) * j / SUBSTEPS
            ub = u + (u1 - u) * (j + 1) / SUBSTEPS
            # (I - h A) x+ = (I + h A) x + h B (ua + ub)
            p1 = beta + h * (a11 * beta + a12 * r) + h * b1 * (ua + ub)
            p2 = r + h * (a21 * beta + a22 * r) + h * b2 * (ua + ub)
            beta = (m22 * p1 - m12 * p2) / det
            r = (m11 * p2 - m21 * p1) / det


SKIP_S = 0.5  # each log's start, where the simulated states converge, is not fit
LINEAR_AY_M_S2 = 2.5  # samples beyond a quarter g of lateral acceleration are not fit
SVF_HZ = 6.0  # the state-variable filter's corner, about the steering's modes
HELD_SPREAD = 0.3  # a held value's error the others' intervals allow for (the file's, +-30 %)
SVF_SPAN = math.sqrt(2.0)  # the corners the method's error is read between: SVF_HZ / and x this
LAG_S = 0.5  # the Newey-West window: the residuals' correlation time is below it
Z95 = 1.959964
# The estimator's own error, measured where the truth is known (tests/test_identify.py: the
# truth plants, linear tyres, on the bus): up to 0.3 % on the cornering stiffnesses and 9 %
# on the torque balance's inertia and damping (sample timing and friction's sign at the
# bus's rates). Each interval holds it beside the statistical error.
FLOOR_LATERAL = 0.005
FLOOR_STEERING = 0.10
POOR = 0.5  # an interval's half-width beyond this share of the estimate: not excited
EXCITED = 0.03  # a torque-balance term below this share of its largest term's: not excited
MIN_STEER_RMS_RAD = math.radians(0.2)  # less steering than this: no cornering to fit
FRICTION_RATE_RAD_S = 0.02  # the smoothing of sgn(delta') (the truth plant's)
STEERING = ("J_w_kg_m2", "b_w_N_m_s_rad", "C3_N_m_rad", "torque_per_amp_N_m_A")


@dataclass(frozen=True)
class Log:
    """One fault-free log on a uniform grid of step T_s (SI; the effort in its unit)."""

    name: str
    T_s: float
    delta_rad: np.ndarray
    effort: np.ndarray | None  # None: no actuator effort on this bus (the lateral stage alone)
    yaw_rate_rad_s: np.ndarray
    speed_m_s: np.ndarray
    driver_torque_N_m: np.ndarray | None = None


@dataclass
class Estimate:
    name: str
    value: float
    half_width: float  # of the 95 % interval
    file_value: float
    used: bool = True  # False: held at the file's value (not excited)
    why: str = ""

    def line(self) -> str:
        held = f"  held at the file's value: {self.why}" if not self.used else ""
        value = f"{self.value:11.5g} ± {self.half_width:<9.3g}"
        return f"{self.name:>20s} = {value} (file {self.file_value:.5g}){held}"


@dataclass
class Identification:
    estimates: list[Estimate]
    quality: dict[str, float]
    warnings: list[str] = field(default_factory=list)
    params: VehicleParams | None = None
    friction_N_m: float = math.nan


def _hac(J: np.ndarray, e: np.ndarray, lags: int) -> np.ndarray:
    """Newey-West covariance (Bartlett weights) of least-squares estimates: H^-1 S H^-1."""
    G = J * e[:, None]
    S = G.T @ G
    for lag in range(1, lags + 1):
        Gamma = G[lag:].T @ G[:-lag]
        S += (1.0 - lag / (lags + 1.0)) * (Gamma + Gamma.T)
    Hinv = np.linalg.pinv(J.T @ J)
    return Hinv @ S @ Hinv


def _jackknife(estimates: np.ndarray) -> np.ndarray:
    """Standard errors of the leave-one-out estimates' rows (G logs; NaN below 3)."""
    G = estimates.shape[0]
    if G < 3:
        return np.full(estimates.shape[1], np.nan)
    return np.sqrt((G - 1) / G * np.sum((estimates - estimates.mean(axis=0)) ** 2, axis=0))


def _fit_rows(log: Log) -> np.ndarray:
    """The samples fit: past the log's start, and where the linear model holds, the lateral
    acceleration V r within LINEAR_AY_M_S2 (beyond it the tyres saturate: fit there, the
    stiffnesses would be the saturated tyres' secant, 16 % low at 4 m/s^2)."""
    rows = np.abs(log.speed_m_s * log.yaw_rate_rad_s) <= LINEAR_AY_M_S2
    rows[: min(round(SKIP_S / log.T_s), log.delta_rad.size // 2)] = False
    return rows


def _simulate(
    p: VehicleParams, log: Log, d0: float, g: float = 1.0, one_step: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(yaw rate, sideslip) of the bicycle of `p` on the log's angle g (delta - d0) and
    speed: simulated, or (`one_step`) each yaw rate predicted from the measured one before."""
    r, beta = np.empty_like(log.delta_rad), np.empty_like(log.delta_rad)
    r_meas = log.yaw_rate_rad_s if one_step else np.empty(0)
    _bicycle_yaw(p.C_af_N_rad, p.C_ar_N_rad, p.m_kg, p.Iz_kg_m2, p.a_m, p.b_m, g,
                 log.delta_rad, log.speed_m_s, d0, log.T_s, r_meas, r, beta)  # fmt: skip
    return r, beta


def fit_lateral(p: VehicleParams, logs: list[Log], fit_ratio: bool, x0: np.ndarray | None = None):
    """Stage 1: log factors of C_af, C_ar (and of the angle's scale g = r_s,file / r_s) and
    each log's steer-angle offset. Returns the least-squares solution (x, Jacobian, residuals)."""
    n_core = 3 if fit_ratio else 2

    def residuals(x):
        q = p.scaled(C_af_N_rad=math.exp(x[0]), C_ar_N_rad=math.exp(x[1]))
        g = math.exp(x[2]) if fit_ratio else 1.0
        out = [(_simulate(q, log, d0, g)[0] - log.yaw_rate_rad_s)[_fit_rows(log)]
               for log, d0 in zip(logs, x[n_core:], strict=True)]  # fmt: skip
        return np.concatenate(out)

    start = np.zeros(n_core + len(logs)) if x0 is None else x0
    sol = scipy.optimize.least_squares(residuals, start, method="lm", x_scale="jac")
    return sol.x, sol.jac, sol.fun


def _svf(x: np.ndarray, T: float, hz: float = SVF_HZ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x through F(s) = w^4 / (s + w)^4 and s F, s^2 F (bilinear, fs = 1/T). Fourth order:
    s^2 F still falls as 1/s^2, so a bus signal's steps and noise do not reach the second
    derivative, whose noise would bias J_w towards 0."""
    w = 2.0 * math.pi * hz
    den = np.poly([-w] * 4)
    out = []
    for num in ([w**4], [w**4, 0.0], [w**4, 0.0, 0.0]):
        bz, az = scipy.signal.bilinear(num, den, fs=1.0 / T)
        out.append(scipy.signal.lfilter(bz, az, x))
    return out[0], out[1], out[2]


def _rate(x: np.ndarray, T: float) -> np.ndarray:
    """x' without delay, for the friction's sign: a central difference smoothed forwards
    and backwards (20 Hz Butterworth); the state-variable filter's rate lags 0.1 s, and a
    sign switched that late is a wrong regressor."""
    bz, az = scipy.signal.butter(2, 20.0, fs=1.0 / T)
    return scipy.signal.filtfilt(bz, az, np.gradient(x, T))


@dataclass(frozen=True)
class Balance:
    """The filtered torque balance of every log: y = X theta, columns STEERING's (the
    torque per ampere's negated: it is on the other side), friction, one constant a log."""

    X: np.ndarray
    y: np.ndarray
    log_of_row: np.ndarray


def torque_balance(
    p: VehicleParams, logs: list[Log], betas: list[np.ndarray], offsets: np.ndarray, hz: float = SVF_HZ
) -> Balance:
    """The balance of every log through the state-variable filter at corner `hz`."""
    with_driver = p.r_c > 0 and all(log.driver_torque_N_m is not None for log in logs)
    rows, ys, owner = [], [], []
    for j, (log, beta, d0) in enumerate(zip(logs, betas, offsets, strict=True)):
        d = log.delta_rad - d0
        alpha = d - beta - p.a_m * log.yaw_rate_rad_s / log.speed_m_s
        _, d_dot, d_ddot = _svf(d, log.T_s, hz)
        u_f = _svf(log.effort, log.T_s, hz)[0]
        friction = _svf(np.tanh(_rate(d, log.T_s) / FRICTION_RATE_RAD_S), log.T_s, hz)[0]
        cols = [d_ddot, d_dot, _svf(alpha, log.T_s, hz)[0], -u_f, friction]
        cols += [np.full(d.shape, float(j == i)) for i in range(len(logs))]
        y = p.r_c * _svf(log.driver_torque_N_m, log.T_s, hz)[0] if with_driver else np.zeros_like(d)
        sk = _fit_rows(log)
        rows.append(np.column_stack(cols)[sk])
        ys.append(y[sk])
        owner.append(np.full(ys[-1].size, j))
    return Balance(np.vstack(rows), np.concatenate(ys), np.concatenate(owner))


def solve_balance(b: Balance, held: dict[int, float]) -> np.ndarray:
    """Least squares of the balance with the columns in `held` fixed at their values."""
    free = [c for c in range(b.X.shape[1]) if c not in held]
    y = b.y - sum((b.X[:, c] * v for c, v in held.items()), np.zeros_like(b.y))
    theta = np.zeros(b.X.shape[1])
    theta[free] = np.linalg.lstsq(b.X[:, free], y, rcond=None)[0]
    for c, v in held.items():
        theta[c] = v
    return theta


def identify(
    p: VehicleParams, logs: list[Log], held_out: list[Log], ratio: float | None = None
) -> Identification:
    """Fit the unknown parameters of eq. (1)-(4) on `logs`, the rest held from `p`; the
    fit's quality on `held_out` (fault-free logs it did not see). `ratio`: the steering
    ratio the logs' steer angle was taken from the handwheel with (None: a road-wheel angle
    is measured), fit too; the vehicle file written holds it as r_s."""
    if not logs:
        raise ValueError("no log to identify from")
    warnings: list[str] = []
    with_driver = p.r_c > 0 and all(log.driver_torque_N_m is not None for log in logs)
    if with_driver and p.k_tb_N_m_rad > 0:  # the angle read above the torsion bar, less its twist
        logs, held_out = [_untwisted(p, lg) for lg in logs], [_untwisted(p, lg) for lg in held_out]
    spread = np.concatenate([lg.delta_rad - np.median(lg.delta_rad) for lg in logs])
    steer_rms = float(np.sqrt(np.mean(spread**2)))
    if steer_rms < MIN_STEER_RMS_RAD:
        warnings.append(
            f"the logs hardly steer ({math.degrees(steer_rms):.2f} deg rms): straight "
            "driving tells nothing of the cornering stiffnesses or the steering; every parameter is held"
        )
        return Identification([], {}, warnings, p)
    est, q, g, offsets = _lateral(p, logs, ratio, warnings)
    friction = math.nan
    if all(lg.effort is not None for lg in logs):
        steer, friction = _steering(p, q, logs, g, offsets, with_driver, warnings)
        est += steer
    else:
        warnings.append(
            "no actuator effort on this bus: the torque balance misses the motor's (or the assist's) torque, "
            "so the steering's parameters (J_w, b_w, the trail, the torque per ampere) are held"
        )
    params = _params(q, {e.name: e.value for e in est if e.used and e.name in STEERING})
    return Identification(est, _quality(params, held_out, g) if held_out else {}, warnings, params, friction)


def _lateral(p: VehicleParams, logs: list[Log], ratio: float | None, warnings: list[str]):
    fit_ratio = ratio is not None
    n_core = 3 if fit_ratio else 2
    x, J, e = fit_lateral(p, logs, fit_ratio)
    sd = np.sqrt(np.diag(_hac(J, e, round(LAG_S / logs[0].T_s))))[:n_core]
    loo = [fit_lateral(p, logs[:j] + logs[j + 1 :], fit_ratio, np.delete(x, n_core + j))[0][:n_core]
           for j in range(len(logs))] if len(logs) >= 3 else []  # fmt: skip
    sd = np.fmax(sd, _jackknife(np.array(loo))) if loo else sd
    names = [("C_af_N_rad", p.C_af_N_rad, 1.0), ("C_ar_N_rad", p.C_ar_N_rad, 1.0)]
    names += [("r_s", ratio, -1.0)] if ratio is not None else []  # g scales the angle: r_s / g
    est = []
    for j, (name, base, sign) in enumerate(names):
        value = base * math.exp(sign * x[j])
        est.append(Estimate(name, value, math.hypot(Z95 * sd[j], FLOOR_LATERAL) * value, base))
    _hold_wide(est)
    q = replace(p, **{e.name: e.value for e in est if e.used})
    # the angle's scale: the ratio's estimate over the one the logs were read with (1: held)
    g = ratio / q.r_s if ratio is not None and est[-1].used else 1.0
    if len(logs) < 3:
        warnings.append("fewer than 3 logs: the intervals see the noise, not how the fit moves between logs")
    return est, q, g, g * x[n_core:]


def _steering(p, q, logs, g, offsets, with_driver, warnings) -> tuple[list[Estimate], float]:
    """Stage 2 on the logs scaled by g: the estimates of STEERING, and Coulomb friction."""
    scaled = [replace(lg, delta_rad=g * lg.delta_rad) for lg in logs]
    betas = [_simulate(q, lg, d0)[1] for lg, d0 in zip(scaled, offsets, strict=True)]
    b = torque_balance(q, scaled, betas, offsets)
    files = (p.J_w_kg_m2, p.b_w_N_m_s_rad, q.C3_N_m_rad, p.torque_per_amp_N_m_A)
    held = {} if with_driver else {3: files[3]}  # no driver's torque: the balance's scale
    if not with_driver:
        warnings.append(
            "no driver's torque (or r_c = 0): the torque balance has no scale, so the torque per ampere is "
            "held at the file's value and J_w, b_w and the trail are fit relative to it"
        )
    est = []
    while True:
        theta = solve_balance(b, held)
        terms = [float(np.std(b.X[:, c] * theta[c])) for c in range(b.X.shape[1] - len(logs))]
        share = [t / max(terms) for t in terms]
        weak = [c for c in range(4) if c not in held and share[c] < EXCITED]
        if not weak:
            break
        c = min(weak, key=lambda c: share[c])
        held[c] = files[c]
        est.append(Estimate(STEERING[c], float(theta[c]), math.nan, files[c], False,
                            f"its term is {share[c]:.1%} of the balance's largest"))  # fmt: skip
    free = [c for c in range(b.X.shape[1]) if c not in held]
    cov = _hac(b.X[:, free], b.y - b.X @ theta, round(LAG_S / logs[0].T_s))
    sd = dict(zip(free, np.sqrt(np.diag(cov)), strict=True))
    loo = (
        np.array([solve_balance(_without(b, j), held)[:4] for j in range(len(logs))])
        if len(logs) >= 3
        else None
    )
    # the method's own error: errors in the filtered regressors depend on the filter, so the
    # estimates' move between corners an octave apart bounds it
    moved = [solve_balance(torque_balance(q, scaled, betas, offsets, hz), held)[:4] - theta[:4]
             for hz in (SVF_HZ / SVF_SPAN, SVF_HZ * SVF_SPAN)]  # fmt: skip
    # and what a value held for want of excitation moves the rest by, were the file HELD_SPREAD
    # off (not the torque per ampere without a driver's torque: the balance's given scale)
    weak = [c for c in held if any(e.name == STEERING[c] for e in est)]
    moved += [solve_balance(b, {**held, c: held[c] * f})[:4] - theta[:4]
              for c in weak for f in (1.0 - HELD_SPREAD, 1.0 + HELD_SPREAD)]  # fmt: skip
    method = np.max(np.abs(moved), axis=0)
    for c in (c for c in range(4) if c not in held):
        s = max(sd[c], _jackknife(loo)[c]) if loo is not None else sd[c]
        half = math.hypot(Z95 * float(s), method[c], FLOOR_STEERING * theta[c])
        est.append(Estimate(STEERING[c], float(theta[c]), half, files[c]))
    _hold_wide(est)
    est.sort(key=lambda e: STEERING.index(e.name))
    for e in est:
        if not e.used:
            warnings.append(
                f"{e.name}: not excited by these logs ({e.why}); held at the file's {e.file_value:.5g}"
            )
    return est, float(theta[4])


def _without(b: Balance, j: int) -> Balance:
    keep = b.log_of_row != j
    return Balance(b.X[keep], b.y[keep], b.log_of_row[keep])


def _untwisted(p: VehicleParams, log: Log) -> Log:
    """The road wheels' angle of a column sensor's: its reading less tau_d / (k_tb r_c)."""
    assert log.driver_torque_N_m is not None
    return replace(log, delta_rad=log.delta_rad - p.twist_rad_per_N_m * log.driver_torque_N_m)


def _hold_wide(est: list[Estimate]) -> None:
    for e in est:
        if e.used and not (math.isfinite(e.half_width) and e.value > 0 and e.half_width <= POOR * e.value):
            e.used = False
            e.why = f"its interval is wider than {POOR:.0%} of it"


def _params(q: VehicleParams, steer: dict[str, float]) -> VehicleParams:
    """The vehicle file of the estimates: the trail split as the file splits it, the torque
    per ampere as the motor constant k_m with the ratios and efficiency held."""
    out = {name: steer[name] for name in ("J_w_kg_m2", "b_w_N_m_s_rad") if name in steer}
    if "C3_N_m_rad" in steer:
        trail = steer["C3_N_m_rad"] / q.C_af_N_rad
        share = q.t_p_m / (q.t_p_m + q.t_m_m)
        out["t_p_m"], out["t_m_m"] = trail * share, trail * (1.0 - share)
    if "torque_per_amp_N_m_A" in steer:
        out["k_m_N_m_A"] = q.k_m_N_m_A * steer["torque_per_amp_N_m_A"] / q.torque_per_amp_N_m_A
    return replace(q, **out)


def _quality(p: VehicleParams, logs: list[Log], g: float) -> dict[str, float]:
    """The fit on held-out logs (each with its steer-angle offset fit, the model held):
    - yaw_sim: the yaw rate the bicycle simulates from the steer angle alone;
    - yaw_step, steer_step: one-step predictions of the increments r[k+1] - r[k] (the
      bicycle from the measured r, the simulated beta and delta) and delta[k+1] - delta[k]
      (the torque balance's acceleration on the measured rate and torques, friction aside).
    Each as rms (rad/s, rad) and R^2 = 1 - SSE / SS of what it predicts."""
    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"yaw_sim": [], "yaw_step": [], "steer_step": []}
    for log in logs:
        lg = replace(log, delta_rad=g * log.delta_rad)
        sk = _fit_rows(lg)

        def res(o, lg=lg, sk=sk):
            return (_simulate(p, lg, o[0])[0] - lg.yaw_rate_rad_s)[sk]

        d0 = scipy.optimize.least_squares(res, np.zeros(1), method="lm").x[0]
        r_sim, beta = _simulate(p, lg, d0)
        parts["yaw_sim"].append((r_sim[sk] - lg.yaw_rate_rad_s[sk], lg.yaw_rate_rad_s[sk]))
        d, r, T = lg.delta_rad - d0, lg.yaw_rate_rad_s, lg.T_s
        r_next = _simulate(p, lg, d0, one_step=True)[0][1:]  # of r[k + 1], from r[k]
        meas = np.diff(r)
        parts["yaw_step"].append(((r_next - r[:-1] - meas)[sk[1:]], meas[sk[1:]]))  # by the sample predicted
        if lg.effort is None:
            continue
        torque = p.torque_per_amp_N_m_A * lg.effort
        if lg.driver_torque_N_m is not None and p.r_c > 0:
            torque = torque + p.r_c * lg.driver_torque_N_m
        alpha = d - beta - p.a_m * r / lg.speed_m_s
        rate = np.diff(d)[:-1] / T
        acc = (torque[1:-1] - p.b_w_N_m_s_rad * rate - p.C3_N_m_rad * alpha[1:-1]) / p.J_w_kg_m2
        meas = np.diff(d)[1:]
        parts["steer_step"].append(((rate * T + acc * T * T - meas)[sk[2:]], meas[sk[2:]]))
    out = {}
    for key, pieces in parts.items():
        if not pieces:
            continue
        e = np.concatenate([a for a, _ in pieces])
        y = np.concatenate([b for _, b in pieces])
        out[f"{key}_rms"] = float(np.sqrt(np.mean(e * e)))
        out[f"{key}_r2"] = float(1.0 - np.sum(e * e) / np.sum((y - y.mean()) ** 2))
    return out
