"""A few steps of ``examples/06_train_through_front_end.py`` (issue: loss decreases, gradients finite)."""

import importlib.util
from pathlib import Path

import torch

PATH = Path(__file__).resolve().parents[1] / "examples" / "06_train_through_front_end.py"


def _load():
    spec = importlib.util.spec_from_file_location("train_example", PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_training_through_the_front_end_reduces_the_loss_and_reaches_defocus():
    ex = _load()
    torch.manual_seed(0)
    model = ex.Observer(ex.EyeFrontEnd())
    # gradients of one step: finite everywhere, and non-zero at the learnable defocus (the eye is 0.6 D out
    # of focus, so the loss depends on it through the PSFs)
    rgb, labels = ex.gabor_batch(8, torch.Generator().manual_seed(3))
    loss = torch.nn.functional.cross_entropy(model(rgb.float(), torch.Generator().manual_seed(4)), labels)
    loss.backward()
    d = model.front_end.defocus_diopters.grad
    assert d is not None and torch.isfinite(d) and float(d.abs()) > 0
    assert all(torch.isfinite(p.grad).all() for p in model.cnn.parameters())
    model.zero_grad()
    # the same 8 clearly visible Gabors for 16 steps (fresh photon noise and random eyes each step): the loss must fall
    # well below chance (ln 2 = 0.693); a mean over the last 3 steps tolerates the noise
    losses = ex.train(model, steps=16, batch_size=8, fixed_batch=True, lr=1e-2, contrast=(0.2, 0.4))
    assert all(torch.isfinite(torch.tensor(losses)))
    assert sum(losses[-3:]) / 3 < 0.6 * sum(losses[:3]) / 3


def test_rgb_baseline_learns():
    ex = _load()
    torch.manual_seed(0)
    model = ex.Observer(None)
    losses = ex.train(model, steps=30, batch_size=16)
    assert sum(losses[-5:]) / 5 < 0.5 * sum(losses[:5]) / 5
