"""Layouts of the core's two flat buffers: the calibration's and the state's.

The kernels read them by these names; flat float64 buffers keep a step called from
Python within its budget (two array arguments), where records would cost more.
"""

N_STATE = 4  # x = [beta, r, delta, delta_dot] of eq. (4)
BETA, R, DELTA, DELTA_DOT = range(N_STATE)  # offset of each component within an observer's x_hat
# One observer row: Phi (row major), then Gamma_i (per A), then Gamma_r (per rad/s).
G_I = N_STATE * N_STATE
G_R = G_I + N_STATE
N_ROW = G_R + N_STATE

# One row of the bicycle model of eq. (1)-(2) alone, driven by the measured steer angle:
# Phi_b (2x2, row major, over [beta, r]), then Gamma_d (per rad).
N_BROW = 6
GB_D = 4

# Layout of the calibration buffer: a header, then obs[j, k, :] rows (three observers),
# then thr[q, k], then the bicycle rows bike[k, :].
C_VMIN, C_VMAX, C_LOGV0, C_INVDLOG = range(4)  # speed range, and its log grid (position per log V)
C_B0, C_B1, C_B2, C_A1, C_A2 = range(4, 9)  # H(z) of eq. (6)
C_INV_RS, C_DECAY, C_CAP = range(9, 12)  # excitation: 1/r_s, decay per step, cap (rad)
# grid rows; isolation window, warm-up, ride-through and its settling (steps); index of thr[0, 0]
C_NGRID, C_WINDOW, C_WARMUP, C_RIDE, C_SETTLE, C_THR = range(12, 18)
# isolation rule (ISO_PAPER, ISO_SIGNATURE), its margin and window (steps); index of bike[0]
C_RULE, C_MARGIN, C_SIGWIN, C_BIKE = range(18, 22)
C_JUMP = 22  # the signature rule's shortcut: the least second difference of a sensor step (rad)
# Change detection beside the thresholds (firmware_model.cusum): on (1) or off (0), Page's
# reference k (in whitened sigmas), then per structured residual, in the order CU_B, CU_3,
# CU_1 of the signature rule, its AR(2) whitening a1, a2, 1 / sigma_e and 1 / h.
C_CUSUM, C_CU_K = 23, 24
C_CU_AR = 25
CU_A1, CU_A2, CU_INV_SIGMA, CU_INV_H = range(4)
N_CU_C = 4  # constants per residual
CU_B, CU_3, CU_1 = range(3)
N_CU = 3
# Slow faults beside both (firmware_model.drift): on (1) or off (0), the forgetting
# weight 1 - lambda per step, the slow window (steps), the command's slow level assumed
# while the handwheel angle is unknown (rad), and the index of the slow thresholds'
# block: rows SL_THR_B, SL_THR_3, SL_THR_1 then their gains, n values each.
C_SLOW = C_CU_AR + N_CU * N_CU_C
C_SL_ALPHA, C_SL_WIN, C_SL_CAP, C_SL_THR = range(C_SLOW + 1, C_SLOW + 5)
SL_THR_B, SL_THR_3, SL_THR_1, SL_GAIN_B, SL_GAIN_3, SL_GAIN_1 = range(6)
N_SL_ROWS = 6
# The bicycle residual's model-error allowance: thr_b grows by this share of P, the decaying
# peak of the filtered yaw rate the bicycle model predicts (firmware_model.blocks.model_activity).
C_SHARE_B = C_SL_THR + 1
# The driver's column torque, the model's second known input (EPS): B's second column over
# its first, in effort units per N m (0: no second input, steer-by-wire). Both torques act on
# the steering's inertia in eq. (3), so the columns are parallel and Gamma_t = this x Gamma_i.
C_DRIVER = C_SHARE_B + 1
# The column sensor reads the handwheel above the torsion bar: the road wheels' angle is
# its reading less the bar's twist, this (rad per N m, 1 / (k_tb r_c)) x the driver's torque.
C_TWIST = C_DRIVER + 1
C_OBS = C_TWIST + 1  # first observer row: observer 1's n rows, then observer 2's, then 3's
N_OBS = 3
# Rows q of the threshold block (n values each, one per grid speed), in `buffer`'s order:
# rho1, rho2 (the paper's), rho3 = delta_hat1 - delta_hat3 and the bicycle's yaw residual.
T_THR1, T_THR2, T_GAIN1, T_GAIN2, T_THR3, T_GAIN3, T_THRB, T_GAINB = range(8)
N_THR_ROWS = 8
ISO_PAPER, ISO_SIGNATURE = 0, 1

# Layout of the state buffer: continuous states, then the integer logic (held as floats,
# exact far beyond any run length).
X1, X2 = 0, N_STATE  # observer states x_hat_1, x_hat_2
W1, W2, W3 = 8, 10, 12  # filter states (transposed direct form II) of rho1, rho2, command
RAW1, RAW2, FILT1, FILT2 = 14, 15, 16, 17  # last residuals, raw and filtered (rad)
EXC, THR1, THR2 = 18, 19, 20  # excitation E and the thresholds in force (rad)
S_STATUS, S_DIAG, S_NEED_INIT, S_WARM, S_PENDING, S_WAITED, S_SEEN1, S_SEEN2, S_STEPS = range(21, 30)
# ride-through: the gap bucket (steps), and the last valid current and speed
S_GAP, S_I_HOLD, S_V_HOLD = range(30, 33)
# The structured residuals: observer 3 and the bicycle model's states, their residual
# filters, raw and filtered values (rad; the bicycle's rad/s), thresholds in force, and
# the peaks of |residual| / threshold since the isolation window opened.
X3, XB = 33, 37  # x_hat_3 (4), x_b = [beta, r] (2)
W4, W5 = 39, 41  # filter states of rho3 and of the bicycle residual rho_b
RAW3, RAWB, FILT3, FILTB, THR3, THRB = range(43, 49)
PK_B, PK_3, PK_1 = range(49, 52)  # peaks of rho_b, rho3, rho1 (normalised; contiguous, in this order)
S_D_HOLD = 52  # the last valid steer angle (the bicycle's input while riding through)
S_D1 = 53  # the last first difference of the raw rho1 (rad per step)
S_EXC_STANDIN = 54  # E holds the cap for a command unknown since the start
# CUSUM state per structured residual (order CU_B, CU_3, CU_1): the last two normalised
# residuals z[k-1], z[k-2] (the whitening's memory) and Page's g+ and g-.
S_CU = 55
SZ1, SZ2, SG_UP, SG_DOWN = range(4)
N_CU_S = 4
# Riding through a gap (firmware_model.ride): the last valid yaw rate, the yaw rate each
# observer was advanced on in the gap, and the invalid steps in a row ridden through.
S_R_HOLD = S_CU + N_CU * N_CU_S
RIDE_MAX = 4  # gaps up to this many steps have their lost samples' corrections restored
S_R_USED = S_R_HOLD + 1  # [step of the gap][observer]: RIDE_MAX x N_OBS values
S_GAP_RUN = S_R_USED + RIDE_MAX * N_OBS
S_SCRATCH = S_GAP_RUN + 1  # a correction propagated: N_STATE values (the bicycle's first 2)
# Slow faults (firmware_model.drift): the slow estimates of the raw rho_b, rho3, rho1 and
# of the driver's road-wheel command, the slow window (open, steps waited, peaks of the
# normalised estimates, contiguous in CU order as PK_*), and the flag of a diagnosis the slow channel drew.
S_SL = S_SCRATCH + N_STATE
SL_B, SL_3, SL_1, SL_CMD = range(S_SL, S_SL + 4)
S_SL_PENDING, S_SL_WAITED, SPK_B, SPK_3, SPK_1, S_SLOW = range(S_SL + 4, S_SL + 10)
# The allowance's filter state (the bicycle's predicted yaw rate through H), its peak hold
# P (rad/s) and the allowance share x P added to thr_b at the last step (rad/s).
W6 = S_SL + 10
PRED_B, ALLOW_B = W6 + 2, W6 + 3
N_S = ALLOW_B + 1

# Columns of the (n, 2) outputs of `run` (residuals, thresholds): observer 1, observer 2.
COL1, COL2 = 0, 1
# Columns of its (n, 5) structured output: rho3', rho_b', thr3, thr_b and thr_b's
# model-error allowance (its share of the bicycle's predicted yaw activity).
SC_RHO3, SC_RHOB, SC_THR3, SC_THRB, SC_ALLOWB = range(5)
# Columns of its (n, 5) slow output: the estimates of rho_b (rad/s), rho3, rho1 (rad),
# the command's slow level (rad, firmware_model.drift.slow_level), and the slow flag
# (1: the diagnosis is the slow channel's).
SLC_B, SLC_3, SLC_1, SLC_CMD, SLC_FLAG = range(5)
