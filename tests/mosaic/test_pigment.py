import numpy as np
import torch

import retinatorch as rt
from retinatorch.mosaic import macular_density, outer_segment_length_um, quantal_efficiency


def test_fundamentals_vs_stockman_sharpe():
    # Foveal cones (OD 0.5/0.5/0.4, macular 0.35) behind the ISETBio lens form the Stockman & Sharpe
    # (2000) 2° fundamentals (colour-science's table, energy units -> quanta by dividing by λ);
    # shapes agree to 0.5% of the peak (same underlying pigment, lens and macular tables)
    wl = rt.wavelengths_nm(400, 700, 2)
    qe = quantal_efficiency(wl, torch.tensor([0, 1, 2]), torch.zeros(3), vary_macular=True)
    ours = qe * rt.lens_transmittance(wl)[None]
    ours = ours / ours.max(1, keepdim=True).values
    ss = rt.datasets.cie.stockman_sharpe_2deg_fundamentals(wl).T / wl[None]
    ss = ss / ss.max(1, keepdim=True).values
    assert float((ours - ss).abs().max()) < 5e-3


def test_peak_quantal_efficiency():
    # thin-pigment limit: absorptance -> 1 - 10^-OD at the pigment peak; times 2/3 and the macular filter
    wl = rt.wavelengths_nm(400, 700, 1)
    qe = quantal_efficiency(wl, torch.tensor([0]), torch.tensor([30.0]), vary_outer_segment=False)
    peak = float(qe.max())
    assert abs(peak - 2 / 3 * (1 - 10**-0.5)) < 0.01  # macular ~0.0014 at 30 deg, absorbance peak ~1


def test_outer_segment_table():
    e = np.array([0.0, 1.82, 4.86, 9.86, 19.78, 39.9, 60.0])
    np.testing.assert_allclose(outer_segment_length_um(e).numpy(), [47.81, 26.16, 21.2, 21.2, 21.2, 13.22, 13.22])
    assert abs(float(outer_segment_length_um(0.91)) - 0.5 * (47.81 + 26.16)) < 1e-12


def test_macular_lorentzian():
    assert abs(float(macular_density(0.0)) - 0.35) < 1e-15
    assert abs(float(macular_density(np.sqrt(3.6028))) - 0.175) < 1e-12


def test_outer_segment_scales_optical_density():
    # at 20 deg the outer segment is 21.11/47.81 of the foveal one (table interpolated between 19.78 and
    # 39.9 deg): OD 0.5 -> 0.221; with the macular
    # pigment held fixed, qe(λ) ratios follow (1 - 10^(-OD a(λ))) exactly
    wl = rt.wavelengths_nm(400, 700, 10)
    qe = quantal_efficiency(wl, torch.tensor([0, 0]), torch.tensor([0.0, 20.0]), vary_macular=False)
    a = rt.datasets.pigments.cone_absorbance(wl)[:, 0]
    os20 = 21.2 + (20 - 19.78) / (39.9 - 19.78) * (13.22 - 21.2)
    expected = (1 - 10 ** (-0.5 * os20 / 47.81 * a)) / (1 - 10 ** (-0.5 * a))
    torch.testing.assert_close(qe[1] / qe[0], expected)
    # with the macular pigment varying, the peripheral cone catches relatively more short-wave light
    qv = quantal_efficiency(wl, torch.tensor([0, 0]), torch.tensor([0.0, 20.0]))
    assert float(qv[1, 5] / qv[1, 15]) > float(qe[1, 5] / qe[1, 15])
