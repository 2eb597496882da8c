"""Test-only reference: scipy's LSODA at rtol 1e-10 on each constant-input interval (restarted at every
step of the input, so the discontinuities are exact)."""

import numpy as np
import torch
from scipy.integrate import solve_ivp

import retinatorch as rt


def reference_current(params, rate, dt_s, state0=None, rtol=1e-10):
    rhs = rt.photocurrent.BiophysicalRHS(params)
    rate = np.asarray(rate, dtype=np.float64)
    y = (rhs.steady_state(torch.tensor(rate[0])) if state0 is None else torch.as_tensor(state0)).numpy()
    out = [float(rhs.current(torch.as_tensor(y)))]
    for k in range(len(rate) - 1):
        xk = torch.tensor(rate[k], dtype=torch.float64)
        f = lambda t, yy: rhs.derivatives(torch.from_numpy(yy), xk).numpy()  # noqa: E731, B023 (called in this iteration)
        y = solve_ivp(f, (0.0, dt_s), y, method="LSODA", rtol=rtol, atol=1e-14).y[:, -1]
        out.append(float(rhs.current(torch.from_numpy(y))))
    return np.array(out)
