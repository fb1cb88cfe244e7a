"""Design time: the model of eq. (4), the observer gains of eq. (5), discretisation.

Uses scipy; its product is a `firmware_model.Calibration`, which is all the
runtime needs.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal

from firmware_model import Calibration
from sbw_can.sim.model import A_matrix, B_matrix, C, driver_effort_per_N_m
from sbw_can.sim.params import VehicleParams


def kalman_L(A: np.ndarray, B: np.ndarray, ratio: float) -> np.ndarray:
    """Observer gain L of eq. (5) from the steady-state continuous Kalman problem.

    Process noise w enters through the current input (x' = A x + B (i + w)), sensor
    noise v on the measured yaw rate (with a second input, the driver's torque, through
    the current's column, B[:, 0], alone: that input is known as the current is); `ratio`
    = E[w^2] / E[v^2] in A^2 / (rad/s)^2.
    Returns L (4x1) with the paper's sign, x_hat' = A x_hat + B i + L (r_hat - r),
    i.e. L = -K with K = P C' / R the Kalman gain.
    """
    if not ratio > 0:
        raise ValueError("noise ratio must be positive")
    # Scale R = 1 and Q = ratio: only the ratio shapes the gain.
    Bi = B[:, :1]
    P = scipy.linalg.solve_continuous_are(A.T, C.T, ratio * (Bi @ Bi.T), np.eye(1))
    K = P @ C.T
    return -K


def observer_poles(A: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Eigenvalues of the error dynamics A + L C (paper's sign of L)."""
    return np.linalg.eigvals(A + L @ C)


def discretise_observer(A: np.ndarray, B: np.ndarray, L: np.ndarray, T_s: float) -> tuple[np.ndarray, ...]:
    """Exact zero-order-hold discretisation of eq. (5) with inputs [i, r].

    x_hat' = (A + L C) x_hat + B i - L r  ->  x_hat[k+1] = Phi x_hat[k] + Gi i[k] + Gr r[k],
    by the exponential of the block matrix [[F, G], [0, 0]] T_s: the computation of
    scipy.signal.cont2discrete(..., method="zoh"), kept here to name its blocks.
    """
    F = A + L @ C
    G = np.hstack([B[:, :1], -L])  # a second input's column is Gamma_i's multiple (model.py)
    n = F.shape[0]
    M = np.zeros((n + 2, n + 2))
    M[:n, :n] = F
    M[:n, n:] = G
    E = scipy.linalg.expm(M * T_s)
    return E[:n, :n], E[:n, n : n + 1], E[:n, n + 1 : n + 2]


def discretise_bicycle(A: np.ndarray, T_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH of the bicycle model of eq. (1)-(2) alone, x_b = [beta, r], driven by the
    steer angle: the upper-left block of A(V) and its steer-angle column (rad input)."""
    M = np.zeros((3, 3))
    M[:2, :2] = A[:2, :2]
    M[:2, 2] = A[:2, 2]
    E = scipy.linalg.expm(M * T_s)
    return E[:2, :2], E[:2, 2]


def jump_threshold_rad(p: VehicleParams, choice: DesignChoice) -> float:
    """The signature rule's shortcut threshold: the second difference of the steer angle
    the whole motor torque can cause in one step, T^2 i_max k / J_w, times a margin. An
    actuator fault cannot bend the measured angle more; a sensor's step can."""
    accel_rad_s2 = choice.jump_current_A * p.torque_per_amp_N_m_A / p.J_w_kg_m2
    return choice.jump_margin * choice.T_s_s**2 * accel_rad_s2


def residual_filter(T_s: float) -> tuple[float, float, float, float, float]:
    """Bilinear discretisation of H(s) = s^2 / (s^2 + 20 s + 100), eq. (6).

    Returns (b0, b1, b2, a1, a2) of H(z) = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2).
    """
    b, a = scipy.signal.bilinear([1.0, 0.0, 0.0], [1.0, 20.0, 100.0], fs=1.0 / T_s)
    b = b / a[0]
    a = a / a[0]
    return float(b[0]), float(b[1]), float(b[2]), float(a[1]), float(a[2])


def filtered_noise_gain(T_s: float) -> float:
    """The rms of H(z)'s output per rms of white noise in: sqrt(sum h[k]^2), eq. (6)."""
    b0, b1, b2, a1, a2 = residual_filter(T_s)
    impulse = np.zeros(round(2.0 / T_s))  # H's poles at -10 rad/s: gone within 2 s
    impulse[0] = 1.0
    h = scipy.signal.lfilter([b0, b1, b2], [1.0, a1, a2], impulse)
    return float(np.sqrt(np.sum(h * h)))


def speed_grid(v_min: float, v_max: float, n: int) -> np.ndarray:
    """Logarithmic speed grid of the calibration tables (same law as the core's lookup)."""
    return v_min * np.exp(np.arange(n) * (math.log(v_max / v_min) / (n - 1)))


@dataclass(frozen=True)
class DesignChoice:
    """What a calibration is designed from, beyond the vehicle parameters."""

    T_s_s: float = 0.005
    n_grid: int = 521
    ratio1: float = 1e-4
    ratio2: float = 1e4
    ratio3: float = 1e6  # observer 3, the partner of observer 1 in rho3
    isolation: str = "paper"
    isolation_margin: float = 2.0
    signature_window_s: float = 0.06
    # the actuator's current limit: the largest torque a motor fault can take away, which
    # bounds the steer angle's second difference an actuator fault can cause
    jump_current_A: float = 60.0
    jump_margin: float = 1.25
    isolation_window_steps: int = 4
    warmup_s: float = 1.0
    ride_through_s: float = 0.0  # gaps the core predicts through; 0: re-initialise on any
    settle_s: float = 0.0  # after a gap ridden through, decisions held off this long
    variant: str = "paper"
    # Threshold schedule: breakpoints (m/s) and filtered thresholds (rad), linear in between.
    threshold_speeds_m_s: tuple[float, ...] = (3.0, 40.0)
    threshold1_rad: tuple[float, ...] = (1e-3, 1e-3)
    threshold2_rad: tuple[float, ...] = (1e-3, 1e-3)
    # Growth of each threshold with the driver's steering activity E (rad/rad), per breakpoint.
    threshold_gain1: tuple[float, ...] = (0.0, 0.0)
    threshold_gain2: tuple[float, ...] = (0.0, 0.0)
    # The structured residuals' schedule: rho3 (rad) and the bicycle's rho_b (rad/s).
    threshold3_rad: tuple[float, ...] = (1e-3, 1e-3)
    threshold_b_rad_s: tuple[float, ...] = (1e-3, 1e-3)
    threshold_gain3: tuple[float, ...] = (0.0, 0.0)
    threshold_gain_b: tuple[float, ...] = (0.0, 0.0)
    excitation_tau_s: float = 1.0
    excitation_cap_deg: float = 5.0
    # Change detection beside the thresholds (firmware_model.cusum; empty h: off): Page's
    # reference k, per structured residual (rho_b, rho3, rho1) the AR(2) whitening
    # (a1, a2, sigma_e) and h, fitted from fault-free runs (sbw_can.sim.cusum).
    cusum_k: float = 1.0
    cusum_ar: tuple[tuple[float, float, float], ...] = ()
    cusum_h: tuple[float, ...] = ()
    # Slow faults (firmware_model.drift; slow_tau_s 0: off): the estimates' time constant
    # 1 / (1 - lambda) in s, the slow window, the command's slow level assumed while the
    # handwheel is unknown, and the schedule fitted on fault-free runs (sbw_can.sim.campaign
    # fit_slow; empty: the estimates run and decide nothing).
    slow_tau_s: float = 0.0
    slow_window_s: float = 10.0
    slow_cap_deg: float = 5.0
    slow_speeds_m_s: tuple[float, ...] = ()
    slow_threshold_b_rad_s: tuple[float, ...] = ()
    slow_threshold3_rad: tuple[float, ...] = ()
    slow_threshold1_rad: tuple[float, ...] = ()
    slow_gain_b: tuple[float, ...] = ()
    slow_gain3: tuple[float, ...] = ()
    slow_gain1: tuple[float, ...] = ()
    # thr_b's model-error allowance: this share of the yaw activity the bicycle predicts
    model_share_b: float = 0.0


# The slow schedule's fields and their [slow.<variant>] keys (angles in degrees there):
# the thresholds of rho_b, rho3, rho1 (campaign.SLOW_RESIDUALS' order), then their gains.
SLOW_KEYS = (
    ("slow_threshold_b_rad_s", "rhob_deg_s"), ("slow_threshold3_rad", "rho3_deg"),
    ("slow_threshold1_rad", "rho1_deg"),
    ("slow_gain_b", "gainb"), ("slow_gain3", "gain3"), ("slow_gain1", "gain1"),
)  # fmt: skip


# The structured residuals of the change detection, in firmware_model.layout's order
# (CU_B, CU_3, CU_1): the suffixes of a [cusum.<variant>] fit's ar_* rows.
CUSUM_RESIDUALS = ("b", "3", "1")


def _cusum_fields(settings: dict, variant: str, var: dict, need_fit: bool) -> dict:
    """The DesignChoice fields of a variant's change detection: none unless its
    `evaluation` is "cusum", then its fit from the settings' [cusum.<variant>] (without
    one and not `need_fit`: off, as the campaign that makes the fit runs)."""
    evaluation = var.get("evaluation", "threshold")
    if evaluation == "threshold":
        return {}
    if evaluation != "cusum":
        raise ValueError(
            f"variant {variant!r}: evaluation must be 'threshold' or 'cusum', not {evaluation!r}"
        )
    fit = settings.get("cusum", {}).get(variant)
    if fit is None and not need_fit:
        return {}
    if fit is None:
        raise ValueError(
            f"variant {variant!r} evaluates by CUSUM but the settings hold no [cusum.{variant}] fit: "
            f"`sbw-can thresholds --write --variant {variant}` makes it"
        )
    rows = tuple(tuple(float(x) for x in fit[f"ar_{name}"]) for name in CUSUM_RESIDUALS)
    return {"cusum_k": float(fit["k"]), "cusum_ar": rows, "cusum_h": tuple(float(h) for h in fit["h"])}


def _slow_fields(settings: dict, variant: str, var: dict, need_fit: bool) -> dict:
    """The DesignChoice fields of a variant's slow channel: none unless it sets slow_tau_s,
    then its schedule from the settings' [slow.<variant>] (without one and not `need_fit`:
    the estimates run undecided, as the campaign that fits them runs)."""
    tau = float(var.get("slow_tau_s", 0.0))
    if tau == 0.0:
        return {}
    if not (math.isfinite(tau) and tau > 0):
        raise ValueError(f"variant {variant!r}: slow_tau_s must be a positive time, not {tau!r}")
    out = {"slow_tau_s": tau, "slow_window_s": float(var.get("slow_window_s", 10.0))}
    out["slow_cap_deg"] = float(var.get("slow_cap_deg", 5.0))
    fit = settings.get("slow", {}).get(variant)
    if fit is None and need_fit:
        raise ValueError(
            f"variant {variant!r} has a slow channel but the settings hold no [slow.{variant}] fit: "
            f"`sbw-can thresholds --write --variant {variant}` makes it"
        )
    if fit is not None:
        out["slow_speeds_m_s"] = tuple(float(v) for v in fit["speeds_m_s"])
        for name, key in SLOW_KEYS:
            scale = math.radians if key.endswith(("_deg", "_deg_s")) else float
            out[name] = tuple(scale(float(x)) for x in fit[key])
    return out


def checked(c: DesignChoice) -> DesignChoice:
    """`c` if the design can stand on it; ValueError naming the first value that cannot
    (NaN fails every comparison, so it fails here too). A NaN threshold is allowed: a
    speed bin `calibrate` had no data for, SUSPENDED in the core."""
    positive = (
        "T_s_s",
        "ratio1",
        "ratio2",
        "ratio3",
        "signature_window_s",
        "jump_current_A",
        "excitation_tau_s",
    )
    at_least_0 = ("warmup_s", "ride_through_s", "settle_s", "excitation_cap_deg", "model_share_b")
    bad = [k for k in positive if not 0 < getattr(c, k) < math.inf]
    bad += [k for k in at_least_0 if not 0 <= getattr(c, k) < math.inf]
    bad += [] if c.n_grid >= 2 and c.isolation_window_steps >= 1 else ["n_grid or isolation_window_steps"]
    bad += [] if c.isolation in ("paper", "signature") else ["isolation (paper or signature)"]
    bad += [] if 1.0 <= c.isolation_margin < math.inf else ["isolation_margin (at least 1)"]
    v = c.threshold_speeds_m_s
    if not (v and 0 < v[0] and v[-1] < math.inf and all(a < b for a, b in itertools.pairwise(v))):
        bad.append("speeds_m_s (one or more, rising, positive)")
    for name in ("threshold1_rad", "threshold2_rad", "threshold3_rad", "threshold_b_rad_s"):
        row = getattr(c, name)
        if len(row) != len(v) or not all(t > 0 or math.isnan(t) for t in row) or math.inf in row:
            bad.append(f"{name} (one positive value a speed, NaN for a bin without data)")
    for name in ("threshold_gain1", "threshold_gain2", "threshold_gain3", "threshold_gain_b"):
        row = getattr(c, name)
        if len(row) != len(v) or not all(0 <= g < math.inf or math.isnan(g) for g in row):
            bad.append(f"{name} (one value >= 0 a speed)")
    if bad:
        raise ValueError(f"calibration settings (variant {c.variant!r}): out of range: {', '.join(bad)}")
    return c


def choice_from_settings(settings: dict, variant: str | None = None, cusum_fit: bool = True) -> DesignChoice:
    """Build a `DesignChoice` from calibration.toml for one of its variants; `cusum_fit`
    False: a CUSUM variant without its fit yet runs on its thresholds alone, a slow
    channel without its schedule undecided (the campaigns that fit them)."""
    try:
        variant = variant or settings["default_variant"]
        core = settings["core"]
        var = settings["variant"][variant]
        thr = settings["thresholds"][variant]
        nb = len(thr["speeds_m_s"])

        def row(key: str, scale=float, default: float | None = None) -> tuple[float, ...]:
            values = thr.get(key, None if default is None else [default] * nb)
            if values is None:
                raise KeyError(key)
            return tuple(scale(v) for v in values)

        signature = var.get("isolation", "paper") == "signature"
        # the structured rows: required by the signature rule, unused by the paper's
        need = None if signature else math.degrees(1e-3)
        return checked(DesignChoice(
            T_s_s=float(core["T_s_s"]),
            n_grid=int(core["n_grid"]),
            isolation_window_steps=int(core["isolation_window_steps"]),
            warmup_s=float(core["warmup_s"]),
            ride_through_s=float(core.get("ride_through_s", 0.0)),
            settle_s=float(var.get("settle_s", core.get("settle_s", 0.0))),  # a variant's own first
            ratio1=float(var["ratio1_A2_per_rad2_s2"]),
            ratio2=float(var["ratio2_A2_per_rad2_s2"]),
            ratio3=float(var.get("ratio3_A2_per_rad2_s2", 1e6)),
            isolation=str(var.get("isolation", "paper")),
            isolation_margin=float(core.get("isolation_margin", 2.0)),
            signature_window_s=float(core.get("signature_window_s", 0.06)),
            jump_current_A=float(core.get("jump_current_A", 60.0)),
            variant=variant,
            threshold_speeds_m_s=tuple(float(v) for v in thr["speeds_m_s"]),
            threshold1_rad=tuple(math.radians(v) for v in thr["rho1_deg"]),
            threshold2_rad=tuple(math.radians(v) for v in thr["rho2_deg"]),
            threshold_gain1=tuple(float(v) for v in thr.get("gain1", [0.0] * len(thr["speeds_m_s"]))),
            threshold_gain2=tuple(float(v) for v in thr.get("gain2", [0.0] * len(thr["speeds_m_s"]))),
            threshold3_rad=row("rho3_deg", math.radians, need),
            threshold_b_rad_s=row("rhob_deg_s", math.radians, need),
            threshold_gain3=row("gain3", float, 0.0),
            threshold_gain_b=row("gainb", float, 0.0),
            excitation_tau_s=float(core["excitation_tau_s"]),
            excitation_cap_deg=float(core["excitation_cap_deg"]),
            model_share_b=float(var.get("model_share_b", 0.0)),
            **_cusum_fields(settings, variant, var, cusum_fit),
            **_slow_fields(settings, variant, var, cusum_fit),
        ))  # fmt: skip
    except KeyError as exc:
        raise ValueError(f"calibration settings: missing {exc} (variant {variant!r})") from exc
    except (TypeError, AttributeError, OverflowError) as exc:  # a table for a number, inf for a count
        raise ValueError(
            f"calibration settings: a value of the wrong kind ({exc}; variant {variant!r})"
        ) from exc


def design(p: VehicleParams, choice: DesignChoice) -> Calibration:
    """Tabulate both observers over the speed grid and package the calibration."""
    sched = (
        choice.threshold1_rad, choice.threshold2_rad, choice.threshold_gain1, choice.threshold_gain2,
        choice.threshold3_rad, choice.threshold_b_rad_s, choice.threshold_gain3, choice.threshold_gain_b,
    )  # fmt: skip
    if not all(len(s) == len(choice.threshold_speeds_m_s) for s in sched) or not choice.threshold_speeds_m_s:
        raise ValueError("threshold schedule: speeds, thresholds and gains must have equal length")
    grid = speed_grid(p.v_min_m_s, p.v_max_m_s, choice.n_grid)
    B = B_matrix(p)
    rows: list[list[tuple[float, ...]]] = [[], [], []]
    bike: list[tuple[float, ...]] = []
    for V in grid:
        A = A_matrix(p, float(V))
        for j, ratio in enumerate((choice.ratio1, choice.ratio2, choice.ratio3)):
            L = kalman_L(A, B, ratio)
            Phi, Gi, Gr = discretise_observer(A, B, L, choice.T_s_s)
            rows[j].append(tuple(float(c) for c in (*Phi.ravel(), *Gi.ravel(), *Gr.ravel())))
        Phi_b, G_d = discretise_bicycle(A, choice.T_s_s)
        bike.append(tuple(float(c) for c in (*Phi_b.ravel(), *G_d)))
    thr1, thr2, g1, g2, thr3, thrb, g3, gb = (
        tuple(float(t) for t in np.interp(grid, choice.threshold_speeds_m_s, s)) for s in sched
    )
    return Calibration(
        T_s_s=choice.T_s_s,
        v_min_m_s=p.v_min_m_s,
        v_max_m_s=p.v_max_m_s,
        n_grid=choice.n_grid,
        obs1=tuple(rows[0]),
        obs2=tuple(rows[1]),
        threshold1_rad=thr1,
        threshold2_rad=thr2,
        filter_ba=residual_filter(choice.T_s_s),
        isolation_window_steps=choice.isolation_window_steps,
        warmup_steps=round(choice.warmup_s / choice.T_s_s),
        # at least one step for any ride-through: 5 ms at a 10 ms step is that one step
        ride_through_steps=math.ceil(choice.ride_through_s / choice.T_s_s - 1e-9),
        settle_steps=round(choice.settle_s / choice.T_s_s),
        threshold_gain1=g1,
        threshold_gain2=g2,
        handwheel_ratio=p.r_s,
        excitation_decay=math.exp(-choice.T_s_s / choice.excitation_tau_s),
        excitation_cap_rad=math.radians(choice.excitation_cap_deg),
        ratio1=choice.ratio1,
        ratio2=choice.ratio2,
        variant=choice.variant,
        obs3=tuple(rows[2]),
        bicycle=tuple(bike),
        threshold3_rad=thr3,
        threshold_b_rad_s=thrb,
        threshold_gain3=g3,
        threshold_gain_b=gb,
        isolation=choice.isolation,
        isolation_margin=choice.isolation_margin,
        # at least one step: the window in which both of a fault's residuals must cross
        signature_window_steps=max(1, round(choice.signature_window_s / choice.T_s_s)),
        ratio3=choice.ratio3,
        # the whole motor torque over the steering inertia, over one step squared
        jump_rad=choice.jump_margin
        * choice.T_s_s**2
        * choice.jump_current_A
        * p.torque_per_amp_N_m_A
        / p.J_w_kg_m2,
        cusum_k=choice.cusum_k,
        cusum_ar=choice.cusum_ar,
        cusum_h=choice.cusum_h,
        model_share_b=choice.model_share_b,
        driver_effort_per_N_m=driver_effort_per_N_m(B),
        # the column sensor above the torsion bar (a bar's stiffness given): its twist
        twist_rad_per_N_m=p.twist_rad_per_N_m,
        **_slow_calibration(grid, choice),
    )


def _slow_calibration(grid: np.ndarray, choice: DesignChoice) -> dict:
    """The Calibration fields of the slow channel: its schedule on the speed grid."""
    if choice.slow_tau_s <= 0:
        return {}
    out = {
        "slow_alpha": 1.0 - math.exp(-choice.T_s_s / choice.slow_tau_s),
        "slow_window_steps": max(1, round(choice.slow_window_s / choice.T_s_s)),
        "slow_cap_rad": math.radians(choice.slow_cap_deg),
    }
    if choice.slow_speeds_m_s:
        for name, _ in SLOW_KEYS:
            values = getattr(choice, name)
            if len(values) != len(choice.slow_speeds_m_s):
                raise ValueError("slow schedule: speeds, thresholds and gains must have equal length")
            out[name] = tuple(float(t) for t in np.interp(grid, choice.slow_speeds_m_s, values))
    return out
