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

# Layout of the calibration buffer: a header, then obs[j, k, :] rows, then thr[q, k].
C_VMIN, C_VMAX, C_LOGV0, C_INVDLOG = range(4)  # speed range, and its log grid (position per log V)
C_B0, C_B1, C_B2, C_A1, C_A2 = range(4, 9)  # H(z) of eq. (6)
C_INV_RS, C_DECAY, C_CAP = range(9, 12)  # excitation: 1/r_s, decay per step, cap (rad)
# grid rows; isolation window, warm-up, ride-through and its settling (steps); index of thr[0, 0]
C_NGRID, C_WINDOW, C_WARMUP, C_RIDE, C_SETTLE, C_THR = range(12, 18)
C_OBS = C_THR + 1  # first observer row: observer 1's n rows, then observer 2's
# Rows q of the threshold block (n values each, one per grid speed), in `buffer`'s order.
T_THR1, T_THR2, T_GAIN1, T_GAIN2 = range(4)

# Layout of the state buffer: continuous states, then the integer logic (held as floats,
# exact far beyond any run length).
X1, X2 = 0, N_STATE  # observer states x_hat_1, x_hat_2
W1, W2, W3 = 8, 10, 12  # filter states (transposed direct form II) of rho1, rho2, command
RAW1, RAW2, FILT1, FILT2 = 14, 15, 16, 17  # last residuals, raw and filtered (rad)
EXC, THR1, THR2 = 18, 19, 20  # excitation E and the thresholds in force (rad)
S_STATUS, S_DIAG, S_NEED_INIT, S_WARM, S_PENDING, S_WAITED, S_SEEN1, S_SEEN2, S_STEPS = range(21, 30)
# ride-through: the gap bucket (steps), and the last valid current and speed
S_GAP, S_I_HOLD, S_V_HOLD = range(30, 33)
N_S = 33

# Columns of the (n, 2) outputs of `run` (residuals, thresholds): observer 1, observer 2.
COL1, COL2 = 0, 1
