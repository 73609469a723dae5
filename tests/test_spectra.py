"""CAMB spectra, their cache, birefringent rotation and beams."""
import logging

import numpy as np
import pytest

import saddlestack as ss
from saddlestack import spectra as spectra_mod


def dl(spec, cl):
    ell = spec.ell
    return cl * ell * (ell + 1) / (2 * np.pi)


def test_scalar_units_and_first_peak(scalar_spectra):
    # Independent check against the measured sky: Planck 2018 finds the first TT peak at
    # l ~ 220 with D_l ~ 5700-5800 µK^2; C_l (not D_l) in µK^2 must reproduce that within 5%.
    d = dl(scalar_spectra, scalar_spectra.tt)
    peak = np.argmax(d[100:400]) + 100
    assert 210 <= peak <= 230
    assert d[peak] == pytest.approx(5750, rel=0.05)
    assert scalar_spectra.lensed and scalar_spectra.mode == "scalar"
    assert scalar_spectra.params["nnu"] == 3.046
    # Lensing converts E to B: the scalar BB is non-zero but tiny (D_l < 0.2 µK^2).
    assert 0 < dl(scalar_spectra, scalar_spectra.bb)[2:].max() < 0.2
    assert np.all(scalar_spectra.tb == 0) and np.all(scalar_spectra.eb == 0)


def test_vector_and_tensor_have_primordial_b_modes(scalar_spectra, vector_spectra, tensor_spectra):
    # Vector and tensor perturbations source B modes directly (Hu & White 1997), scalars only
    # through lensing: at l ~ 100 the primordial BB exceeds the lensing BB. (A qualitative
    # check; the vector amplitude itself is pinned by test_vector_amplitude_follows_camb_definition.)
    s, v, t = (dl(x, x.bb)[100] for x in (scalar_spectra, vector_spectra, tensor_spectra))
    assert v > 100 * s
    assert t > s
    # Tensor r=0.1: the temperature quadrupole is a few per cent of the scalar one,
    # and the tensor TT falls off by >100x between l=10 and l=300 (no acoustic driving).
    tt = dl(tensor_spectra, tensor_spectra.tt)
    assert 0.01 < tt[10] / dl(scalar_spectra, scalar_spectra.tt)[10] < 0.2
    assert tt[300] < tt[10] / 100
    assert not vector_spectra.lensed and not tensor_spectra.lensed


def test_run_ini_route_matches_camb_results_object():
    """Vector C_l can only come through camb.run_ini (CAMB's Python results have no vector
    accessor). Check that route on the scalar mode, which the results object does give: the
    same CAMBparams through both routes, so the D_l -> C_l and µK scalings are checked. (The
    vector file's own columns are pinned by test_vector_amplitude_follows_camb_definition;
    tensor-only params do not survive CAMB's write_ini, so that mode cannot be used here.)"""
    camb = pytest.importorskip("camb")
    lmax = 300
    cosmo = dict(ss.FIDUCIAL_PARAMS)
    pars = spectra_mod._camb_params("scalar", lmax, False, cosmo)
    via_ini = spectra_mod._run_ini(pars, lmax, cosmo["TCMB"], "scalar")
    ref = camb.get_results(pars).get_unlensed_scalar_cls(lmax, CMB_unit="muK", raw_cl=True)[: lmax + 1, :4]
    # run_ini writes D_l with 6 significant digits (E15.6), a relative rounding of at most 5e-6
    # (measured 4.8e-6 for the scalars); 1e-5 is twice that. Everything else is the same
    # Fortran computation, so a wrong column, unit or l(l+1)/2pi factor fails by far more.
    np.testing.assert_allclose(via_ini[2:], ref[2:], rtol=1e-5, atol=0)
    assert np.all(via_ini[:2] == 0)


def test_vector_amplitude_follows_camb_definition(tmp_path):
    """The vector C_l against their definition in CAMB (cmbmain.f90, CalcVecCls): with
    P(k) = A_s (k / 0.05 Mpc^-1)^(n_s - 1) (GetInitPowerArrayVec uses ScalarPower),
    C_l^TT = (pi/8) l(l+1) int dln k P(k) Delta_l^T(k)^2 T_CMB^2 and C_l^EE,BB the same with
    (l+2)(l-1), evaluated here from CAMB's vector transfer functions at the multipoles CAMB
    samples (where it does not interpolate in l)."""
    camb = pytest.importorskip("camb")
    lmax = 300
    spec = ss.camb_spectra("vector", lmax=lmax, cache_path=tmp_path)
    cosmo = ss.FIDUCIAL_PARAMS
    pars = spectra_mod._camb_params("vector", lmax, False, dict(cosmo))
    transfer = camb.get_results(pars).get_cmb_transfer_data("vector")
    q, ells = transfer.q, transfer.L
    lnq = np.log(q)
    weight = np.zeros_like(q)  # trapezoid rule in ln q on CAMB's own q grid
    weight[:-1] += np.diff(lnq) / 2
    weight[1:] += np.diff(lnq) / 2
    power = cosmo["As"] * (q / 0.05) ** (cosmo["ns"] - 1)
    keep = (ells >= 2) & (ells <= lmax)
    ell = ells[keep].astype(float)
    t2 = (cosmo["TCMB"] * 1e6) ** 2
    delta = transfer.delta_p_l_k[:, keep]  # sources T, E, B
    ctnorm, lfac = ell * (ell + 1), (ell + 2) * (ell - 1)

    def integral(a, b):
        return (delta[a] * delta[b] * power * weight).sum(axis=1)

    expected = {"tt": ctnorm * integral(0, 0), "ee": lfac * integral(1, 1), "bb": lfac * integral(2, 2),
                "te": np.sqrt(ctnorm * lfac) * integral(0, 1)}
    for name, value in expected.items():
        got, want = getattr(spec, name)[ells[keep]], np.pi / 8 * value * t2
        # 1% (of sqrt(TT EE) for TE, which crosses zero): the trapezoid rule is not CAMB's q
        # quadrature (measured agreement 0.2%). A wrong pi/4 vs pi/8, a missing T_CMB^2, r A_s
        # instead of A_s, a swapped column or a D_l/C_l mix-up is off by 2x to 1e12.
        scale = np.sqrt(spec.tt[ells[keep]] * spec.ee[ells[keep]]) if name == "te" else np.abs(want)
        assert np.max(np.abs(got - want) / scale) < 0.01, name


def test_spectra_do_not_depend_on_the_number_of_threads(tmp_path):
    """CAMB in a process with 1 and with 2 OpenMP threads: the same spectra bit for bit.
    With CAMB on its default (every OpenMP thread) EE differed by 4e-19 of its peak and BB by
    6e-16 (TT, TE equal), and a Dask worker (OMP_NUM_THREADS=1) then stacked other Q, U than
    the process that started it (CI of 2026-12-24). Exact equality is the point: an ensemble
    compares its executors bit for bit (tests/test_ensemble.py)."""
    import os
    import subprocess
    import sys

    code = ("import sys, numpy as np, saddlestack as ss; s = ss.camb_spectra('scalar', lmax=95, cache=False); "
            "np.save(sys.argv[1], np.stack([s.tt, s.ee, s.bb, s.te]))")
    out = []
    for threads in ("1", "2"):
        path = tmp_path / f"omp{threads}.npy"
        env = dict(os.environ, OMP_NUM_THREADS=threads)
        subprocess.run([sys.executable, "-c", code, str(path)], env=env, check=True)
        out.append(np.load(path))
    np.testing.assert_array_equal(out[0], out[1])


def test_cache_hit_skips_camb(spectra_cache, scalar_spectra, monkeypatch):
    def boom(*args):
        raise AssertionError("CAMB must not run on a cache hit")

    monkeypatch.setattr(spectra_mod, "_run_camb", boom)
    again = ss.camb_spectra("scalar", lmax=scalar_spectra.lmax, cache_path=spectra_cache)
    np.testing.assert_array_equal(again.tt, scalar_spectra.tt)


def test_corrupt_cache_entry_is_recomputed(tmp_path, monkeypatch, caplog):
    calls = []

    def fake(mode, lmax, lensed, cosmo):
        calls.append(mode)
        cl = np.zeros((lmax + 1, 4))
        cl[2:, 0] = 1.0 / np.arange(2, lmax + 1) ** 2
        return cl

    monkeypatch.setattr(spectra_mod, "_run_camb", fake)
    first = ss.camb_spectra("tensor", lmax=50, cache_path=tmp_path)
    (entry,) = tmp_path.glob("camb-tensor-*.npz")
    data = entry.read_bytes()
    entry.write_bytes(data[: len(data) // 2])  # a truncated entry
    with caplog.at_level(logging.WARNING, logger="saddlestack.spectra"):
        second = ss.camb_spectra("tensor", lmax=50, cache_path=tmp_path)
    assert calls == ["tensor", "tensor"]
    assert "corrupt" in caplog.text
    np.testing.assert_array_equal(first.tt, second.tt)
    # A bit flip that keeps the file a valid npz is caught by the checksum.
    spec = ss.Spectra.load(entry)
    tampered = ss.Spectra(ell=spec.ell, tt=spec.tt * 1.001, ee=spec.ee, bb=spec.bb, te=spec.te)
    with np.load(entry) as data:
        arrays = dict(data)
    arrays["tt"] = tampered.tt
    np.savez(entry, **arrays)
    with pytest.raises(ss.InputError, match="checksum"):
        ss.Spectra.load(entry)


def test_rotation_formulas_and_composition(scalar_spectra):
    alpha = np.radians(7.0)
    r = scalar_spectra.rotated(alpha)
    s = scalar_spectra
    # Paper eq. (biref_spec), written out independently of the implementation.
    np.testing.assert_allclose(r.tb, s.te * np.sin(2 * alpha), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(r.te, s.te * np.cos(2 * alpha), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(r.eb, 0.5 * (s.ee - s.bb) * np.sin(4 * alpha), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(r.ee, s.ee * np.cos(2 * alpha) ** 2 + s.bb * np.sin(2 * alpha) ** 2, rtol=1e-12)
    np.testing.assert_allclose(r.bb, s.ee * np.sin(2 * alpha) ** 2 + s.bb * np.cos(2 * alpha) ** 2, rtol=1e-12)
    # Rotations form a group: two rotations compose into one (1e-10: float round-off only).
    two = s.rotated(np.radians(3.0)).rotated(np.radians(4.0))
    for name in ("te", "tb", "ee", "bb", "eb"):
        np.testing.assert_allclose(getattr(two, name), getattr(r, name), rtol=1e-10, atol=1e-12)
    assert two.params["alpha"] == pytest.approx(alpha)


def test_with_beam_gaussian(scalar_spectra):
    fwhm = np.radians(30 / 60)
    sigma = fwhm / np.sqrt(8 * np.log(2))
    b = scalar_spectra.with_beam(fwhm)
    ell = scalar_spectra.ell
    # Temperature window of a Gaussian beam: exp(-l(l+1) sigma^2), squared in C_l.
    np.testing.assert_allclose(b.tt, scalar_spectra.tt * np.exp(-ell * (ell + 1) * sigma**2), rtol=1e-10)
    assert b.params["fwhm"] == pytest.approx(fwhm)


def test_save_load_roundtrip(tmp_path, scalar_spectra):
    r = scalar_spectra.rotated(0.01)
    r.save(tmp_path / "s.npz")
    back = ss.Spectra.load(tmp_path / "s.npz")
    for name in ("tt", "ee", "bb", "te", "tb", "eb"):
        np.testing.assert_array_equal(getattr(back, name), getattr(r, name))
    assert back.mode == r.mode and back.lensed == r.lensed
    assert back.params["alpha"] == pytest.approx(0.01)


def test_sum_of_components(scalar_spectra, tensor_spectra):
    total = scalar_spectra + tensor_spectra
    np.testing.assert_allclose(total.bb, scalar_spectra.bb + tensor_spectra.bb)
    assert total.mode == "scalar+tensor"


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"mode": "axion"}, "unknown mode"),
        ({"mode": "scalar", "params": {"mnu": 0.06}}, "massive neutrinos"),
        ({"mode": "scalar", "params": {"hubble": 70}}, "unknown cosmological parameter"),
        ({"mode": "scalar", "params": {"H0": -1}}, "H0"),
        ({"mode": "scalar", "lmax": 1}, "lmax"),
        ({"mode": "scalar", "lmax": 2.5}, "lmax"),
        ({"mode": "tensor", "r": -0.1}, "tensor-to-scalar ratio"),
    ],
)
def test_bad_camb_input(kwargs, match, tmp_path):
    with pytest.raises(ss.InputError, match=match):
        ss.camb_spectra(cache_path=tmp_path, **kwargs)


def test_bad_spectra_and_rotation(scalar_spectra):
    with pytest.raises(ss.InputError, match="non-negative"):
        ss.Spectra(ell=np.arange(10), tt=-np.ones(10), ee=np.zeros(10), bb=np.zeros(10), te=np.zeros(10))
    with pytest.raises(ss.InputError, match="shape"):
        ss.Spectra(ell=np.arange(10), tt=np.ones(9), ee=np.zeros(10), bb=np.zeros(10), te=np.zeros(10))
    with pytest.raises(ss.InputError, match="alpha"):
        scalar_spectra.rotated(np.nan)
    with pytest.raises(ss.InputError, match="corrupt|does not exist"):
        ss.Spectra.load("/nonexistent/spectra.npz")


def test_camb_noise_below_the_floor_is_clipped_and_real_negatives_are_not():
    """CAMB's tensor TT dips below zero by ~1e-12 of its peak near ℓ 2780 (lmax 3009): such
    values become 0; a negative value above CAMB_NOISE_FLOOR of the peak is still refused."""
    cl = np.zeros((10, 4))
    cl[:, 0] = np.linspace(10.0, 1.0, 10)
    cl[7, 0] = -1e-11
    cl[3, 1], cl[5, 1] = 1.0, -1e-12
    cl[4, 3] = -2.0  # TE may be negative
    cl[9, 3] = 1e-12  # TE noise where EE = 0: clipped to 0
    out = spectra_mod._clip_camb_noise(cl, "tensor")
    assert out[7, 0] == 0.0 and out[5, 1] == 0.0 and out[4, 3] == -2.0 and out[9, 3] == 0.0
    np.testing.assert_array_equal(np.delete(out[:, 0], 7), np.delete(cl[:, 0], 7))
    cl[7, 0] = -1e-6  # 1e-7 of the peak: not noise
    bad = spectra_mod._clip_camb_noise(cl, "tensor")
    with pytest.raises(ss.InputError, match="non-negative"):
        ss.Spectra(ell=np.arange(10), tt=bad[:, 0], ee=bad[:, 1], bb=bad[:, 2], te=bad[:, 3], mode="tensor")


def test_tensor_spectra_at_the_papers_lmax(tmp_path):
    """The full-resolution reproduce needs tensor C_ℓ to lmax 3009, where CAMB's TT has the
    dips above (3 s of CAMB)."""
    spec = ss.camb_spectra("tensor", lmax=3009, cache_path=tmp_path)
    assert spec.tt.min() >= 0 and spec.tt[2] > 1e3 * spec.tt[3000] > 0
    # and TE inside ±sqrt(TT EE), as simulate_sky requires (CAMB's TE noise broke it at l 2756)
    assert np.all(spec.te ** 2 <= spec.tt * spec.ee)
