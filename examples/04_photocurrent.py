"""Cone photocurrents to steps and flashes on several backgrounds, foveal vs peripheral parameters.

Writes ``outputs/04_photocurrent.png`` and prints the time each method takes for the same stimuli
(the exponential method on each backend: ``backend="eager"``, and ``"auto"``, which runs the C++ kernel for
CPU inference where a compiler is found, on 10,000 cones; vs torchdiffeq's rk4 at a 0.2 ms step). Runs in a
few seconds on a CPU (plus a one-off build of the C++ kernel, ~2 s).
"""

import time
from pathlib import Path

import torch

import retinatorch as rt

OUT = Path(__file__).resolve().parents[1] / "outputs"


def stimuli(dt, backgrounds, T=1500):
    steps = torch.tensor(backgrounds, dtype=torch.float64).reshape(1, 1, -1).repeat(1, T, 1)
    flashes = steps.clone()
    steps[:, 300:900] *= 4.0  # a 600 ms step to 4x the background
    flashes[:, 300:310] += 1e5  # a 10 ms flash of 1e5 R*/s
    return steps, flashes


def main():
    OUT.mkdir(exist_ok=True)
    dt = 1e-3
    backgrounds = [1e2, 1e3, 1e4, 1e5]
    steps, flashes = stimuli(dt, backgrounds)
    t_ms = torch.arange(steps.shape[1]) * dt * 1e3
    results = {}
    for params in ("foveal", "peripheral"):
        for backend in ("eager", "auto"):
            ode = rt.PhotocurrentODE(params=params, backend=backend)
            t0 = time.perf_counter()
            results[params] = (ode(steps, dt_s=dt), ode(flashes, dt_s=dt))
            print(
                f"{params:10s}: exponential method, backend={backend!r} (ran {ode.backend_in_use}), 2 x "
                f"{len(backgrounds)} cones x 1.5 s: {(time.perf_counter() - t0) * 1e3:.0f} ms"
            )
    # a population: 10,000 cones x 1 s, eager vs auto (the C++ kernel for inference; built once per machine)
    fast = rt.PhotocurrentODE(params="foveal")
    population = torch.logspace(1, 6, 10_000, dtype=torch.float64).repeat(1, 1000, 1)
    population[:, 300:] *= 3.0
    with torch.no_grad():
        timed = []
        for layer in (rt.PhotocurrentODE(params="foveal", backend="eager"), fast):
            t0 = time.perf_counter()
            timed.append((layer(population, dt_s=dt), time.perf_counter() - t0))
    print(
        f"10,000 cones x 1 s: eager {timed[0][1] * 1e3:.0f} ms, {fast.backend_in_use} {timed[1][1] * 1e3:.0f} ms; "
        f"max difference {float((timed[0][0] - timed[1][0]).abs().max()):.1e} pA"
    )
    x = steps[:, :400, :1]  # the first 400 ms of the step on 1e2 R*/s
    t0 = time.perf_counter()
    ref = rt.PhotocurrentODE(params="foveal", method="rk4")(x.repeat_interleave(5, dim=1), dt_s=dt / 5)
    print(
        f"rk4 at 0.2 ms for one cone x 0.4 s: {(time.perf_counter() - t0) * 1e3:.0f} ms; max difference from the "
        f"exponential method {float((ref[:, ::5] - results['foveal'][0][:, :400, :1]).abs().max()):.4f} pA"
    )
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no figure written")
        return
    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
    for col, params in enumerate(("foveal", "peripheral")):
        for row, (name, cur) in enumerate(zip(("4x step", "10 ms flash"), results[params])):
            ax = axes[row, col]
            for i, bg in enumerate(backgrounds):
                ax.plot(t_ms, cur[0, :, i], label=f"{bg:.0e} R*/s")
            ax.set_title(f"{params}: {name} on backgrounds")
            ax.set_ylabel("current (pA)")
            ax.legend(fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("time (ms)")
    fig.tight_layout()
    path = OUT / "04_photocurrent.png"
    fig.savefig(path, dpi=100)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
