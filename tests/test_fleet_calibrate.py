"""`sbw-can calibrate` over many logs on a real Dask LocalCluster: each log's residuals
reduced per speed bin in its task, folded in path order, give the file one process
writes, bit for bit; the per-bin reduction equals the statistics of all samples pooled."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from sbw_can.sim.bounds import line_bound
from sbw_can.sim.campaign import GAIN_GRID, N_RES
from sbw_can.sim.thresholds import LogSamples, bin_sums, log_stats
from tests.fleet_support import fault_free_logs

pytest.importorskip("dask.distributed")


def sbw(*args):
    return subprocess.run([sys.executable, "-m", "sbw_can", *map(str, args)], capture_output=True, text=True)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """Ten fault-free 30 s logs at two speeds over the manoeuvre set, in two directories,
    one of them gzipped."""
    return fault_free_logs(tmp_path_factory.mktemp("fleet-cal"), 10, 30.0, (15.0, 25.0), 400, "run")


def test_the_cluster_writes_the_file_one_process_writes(fleet, tmp_path):
    """One process, two threads (the default local cluster) and two worker processes
    write the same file, bit for bit, and report the same fit."""
    here = tmp_path / "here.toml"
    a = sbw("calibrate", fleet, "--output", here, "--workers", "0", "--json")
    assert a.returncode == 0, a.stderr
    ra = json.loads(a.stdout)
    for shape in (["--workers", "2"], ["--workers", "2", "--processes"]):
        there = tmp_path / f"there{len(shape)}.toml"
        b = sbw("calibrate", fleet / "a", f"{fleet}/b/*", "--output", there, *shape, "--json")
        assert b.returncode == 0, b.stderr
        rb = json.loads(b.stdout)
        assert ra["logs"] == rb["logs"] == 10
        assert here.read_text() == there.read_text()  # thresholds, CUSUM and provenance, bit for bit
        rb.pop("output")
        assert {k: v for k, v in ra.items() if k != "output"} == rb
    covered = [(b["from_m_s"], b["to_m_s"]) for b in ra["bins"] if b["calibrated"]]
    assert len(covered) == 2 and all(lo < v < hi for v, (lo, hi) in zip((15, 25), covered, strict=True))
    assert ra["held_out"][0]["log"].endswith("run4.log") and ra["held_out"][1]["log"].endswith("run9.log.gz")


def test_a_log_that_cannot_be_read_is_named(fleet, tmp_path):
    bad = tmp_path / "logs"
    bad.mkdir()
    for p in sorted((fleet / "a").iterdir())[:3]:
        (bad / p.name).write_bytes(p.read_bytes())
    (bad / "broken.log").write_text("(1.0) can0 nonsense\n" * 3)
    r = sbw("calibrate", bad, "--output", tmp_path / "x.toml", "--workers", "2")
    assert r.returncode != 0 and "broken.log" in r.stderr, r.stderr
    assert not (tmp_path / "x.toml").exists()


def test_bins_reduced_log_by_log_equal_the_pooled_statistics():
    """Random samples split over logs at random: the folded maxima equal the pooled ones
    exactly, the mean excitation within rounding, whatever the split."""
    rng = np.random.default_rng(7)
    speeds, edges = (10.0, 20.0, 30.0), np.array([5.0, 14.0, 24.5, 40.0])
    n = 5000
    v = rng.choice([10.0, 20.0, 30.0], n, p=[0.5, 0.5, 0.0])  # the 30 m/s bin stays empty
    rho, e = np.abs(rng.normal(size=(n, N_RES))), np.abs(rng.normal(size=n))
    cuts = np.sort(rng.choice(np.arange(1, n), 9, replace=False))
    parts = [bin_sums(LogSamples("x", v[s], rho[s], e[s]), edges) for s in np.split(np.arange(n), cuts)]
    total = parts[0]
    for p in parts[1:]:
        total = total + p
    stats, seconds = log_stats(total, speeds, 0.005)
    for b, speed in enumerate(speeds):
        sel = v == speed
        assert seconds[b] == pytest.approx(sel.sum() * 0.005)
        if not sel.any():
            assert np.isnan(stats.peak[b]).all() and stats.mean_excitation[b] == 0.0
            continue
        assert np.array_equal(stats.peak[b, :N_RES], rho[sel].max(axis=0))
        assert np.array_equal(stats.bound[b], line_bound(rho[sel], e[sel], GAIN_GRID))
        assert stats.mean_excitation[b] == pytest.approx(e[sel].mean(), rel=1e-12)


# Dask made unimportable in the command's process: `import dask` raises ImportError there
NO_DASK = (
    "import sys; sys.modules['dask'] = sys.modules['distributed'] = None; "
    "from sbw_can.cli import main; sys.exit(main(sys.argv[1:]))"
)


def without_dask(*args):
    return subprocess.run([sys.executable, "-c", NO_DASK, *map(str, args)], capture_output=True, text=True)


def test_without_the_fleet_extra_many_logs_run_here_and_a_cluster_asked_for_names_it(fleet, tmp_path):
    here, ref = tmp_path / "here.toml", tmp_path / "ref.toml"
    r = without_dask("calibrate", fleet, "--output", here)
    assert r.returncode == 0 and "10 logs in this process" in r.stderr and "sbw-can[fleet]" in r.stderr
    assert sbw("calibrate", fleet, "--output", ref, "--workers", "0").returncode == 0
    assert here.read_text() == ref.read_text()
    r = without_dask("calibrate", fleet, "--output", tmp_path / "x.toml", "--workers", "2")
    assert r.returncode == 2 and "sbw-can[fleet]" in r.stderr and not (tmp_path / "x.toml").exists()
    one = without_dask("replay", fleet / "a" / "run0.log", "--json")  # one log needs no Dask
    assert one.returncode == 0 and json.loads(one.stdout)["frames"] > 0, one.stderr


def test_the_compiled_line_bound_is_the_array_expression_bit_for_bit():
    """bounds.line_bound against max_k(f[k, j] - e[k] g) written as numpy arrays: equal
    bits on random samples of either sign, strided views and one sample; no sample is an
    error, as numpy's max of nothing."""
    rng = np.random.default_rng(21)
    gains = rng.uniform(0.0, 3.0, size=(5, 37))
    for n in (1, 2, 311, 4000):
        f, e = rng.normal(size=(n, 10))[:, ::2], rng.normal(size=2 * n)[::2]
        ref = np.stack([(f[:, j, None] - e[:, None] * gains[j][None, :]).max(axis=0) for j in range(5)])
        assert np.array_equal(line_bound(f, e, gains), ref)
    f[7, 1] = np.nan  # a NaN sample poisons its column's bounds, as in numpy, and no other
    got = line_bound(f, e, gains)
    assert np.isnan(got[1]).all() and not np.isnan(np.delete(got, 1, axis=0)).any()
    with pytest.raises(ValueError, match="no sample"):
        line_bound(np.zeros((0, 5)), np.zeros(0), gains)
