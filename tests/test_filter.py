"""Residual filter of eq. (6), bilinear: frequency response against H(jw)."""

import cmath
import math

import numpy as np
import pytest

from sbw_can.sim.design import residual_filter

T_S = 0.005


def H_s(w):
    s = 1j * w
    return s * s / (s * s + 20 * s + 100)


def H_z(ba, w, T):
    b0, b1, b2, a1, a2 = ba
    z1 = cmath.exp(-1j * w * T)
    return (b0 + b1 * z1 + b2 * z1 * z1) / (1 + a1 * z1 + a2 * z1 * z1)


def test_dc_is_rejected():
    ba = residual_filter(T_S)
    assert abs(H_z(ba, 0.0, T_S)) < 1e-12


def test_half_gain_at_cutoff():
    """|H(j10)| = 100 / |100 - 100 + 200 j| = 0.5 (critically damped double pole at 10 rad/s)."""
    assert abs(H_s(10.0)) == pytest.approx(0.5, rel=1e-12)
    assert abs(H_z(residual_filter(T_S), 10.0, T_S)) == pytest.approx(0.5, rel=0.01)


def test_passes_high_frequencies():
    ba = residual_filter(T_S)
    assert abs(H_z(ba, math.pi / T_S, T_S)) == pytest.approx(1.0, abs=1e-9)  # Nyquist: z = -1
    assert abs(H_s(1e5)) == pytest.approx(1.0, abs=1e-6)


def test_matches_continuous_up_to_tenth_of_sample_rate():
    ba = residual_filter(T_S)
    w_max = 2 * math.pi * (1 / T_S) / 10
    for w in np.linspace(0.5, w_max, 400):
        hz, hs = H_z(ba, w, T_S), H_s(w)
        assert abs(hz - hs) <= 0.01 * abs(hs), w


def test_time_domain_step_follows_the_filter():
    """A unit step into the residual: the response of s^2/(s+10)^2 is (1 - 10 t) e^{-10 t}.
    The bilinear map treats samples as joined by straight lines, so a sampled step acts
    as one half a sample earlier: y[k] = h(t_k + T/2)."""
    import firmware_model.layout as core
    from firmware_model.blocks import biquad as _biquad

    ba = residual_filter(T_S)
    c = np.zeros(core.C_OBS)
    c[core.C_B0 : core.C_A2 + 1] = ba
    s = np.zeros(core.N_S)
    y = np.array([_biquad(c, s, core.W1, 1.0) for _ in range(200)])
    t = np.arange(200) * T_S + T_S / 2
    exact = (1 - 10 * t) * np.exp(-10 * t)
    assert y[0] == pytest.approx(ba[0])
    assert np.abs(y - exact).max() < 1e-3


def test_the_filtered_noise_gain_is_what_white_noise_through_H_shows():
    """sqrt(sum h^2) against white noise itself through H(z): 10^6 samples, within 1 %."""
    import numpy as np
    import scipy.signal

    from sbw_can.sim.design import filtered_noise_gain, residual_filter

    b0, b1, b2, a1, a2 = residual_filter(0.005)
    x = np.random.default_rng(7).normal(size=1_000_000)
    y = scipy.signal.lfilter([b0, b1, b2], [1.0, a1, a2], x)
    assert np.std(y[1000:]) == pytest.approx(filtered_noise_gain(0.005), rel=0.01)
