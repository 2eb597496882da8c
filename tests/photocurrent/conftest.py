"""Fixtures for the photocurrent tests: the backends, and one kernel cache folder for the whole package.

The package's tests build the C++ kernel into one temporary cache folder (not the user's ``~/.cache``), so a
session compiles it once (plus the portable build and one real rebuild in the cache tests); the other cache
tests copy the built files into their own ``tmp_path`` and stand in a copy for the compiler (``fast_build``).
"""

import os
import shutil
import subprocess

import pytest

from retinatorch.photocurrent import native

NO_COMPILER = "no C++ compiler found (set CXX or install g++ or clang++)"


def has_compiler() -> bool:
    return native._compiler() is not None


@pytest.fixture(scope="package", autouse=True)
def package_kernel_cache(tmp_path_factory):
    """``$RETINATORCH_CACHE_DIR`` for the package's tests: one folder, so the kernel is built once."""
    folder = tmp_path_factory.mktemp("retinatorch-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RETINATORCH_CACHE_DIR", str(folder))
        yield folder


@pytest.fixture
def needs_compiler():
    if not has_compiler():
        pytest.skip(NO_COMPILER)


def _backend(name):
    if name != "eager" and not has_compiler():
        pytest.skip(f"{NO_COMPILER}: backend={name!r} is not tested")
    return name


# torch.compile compiles the 8-step chunk anew for each shape, dtype and threshold (5-20 s each here), so the
# compile cases of the parametrised tests are marked slow; test_backend_equals_eager* (``any_backend``,
# ``any_torch_backend``) and test_backends.py cover it in every run
_COMPILE_SLOW = pytest.param("compile", marks=pytest.mark.slow)


@pytest.fixture(params=["eager", _COMPILE_SLOW, "native"])
def backend(request):
    """Each backend of the exponential method (``compile`` and ``native`` need a C++ compiler: skipped,
    saying so, where none is found; ``compile`` marked slow)."""
    return _backend(request.param)


@pytest.fixture(params=["eager", _COMPILE_SLOW])
def torch_backend(request):
    """The torch backends (gradients, any device, substeps > 1; ``native`` serves CPU inference only)."""
    return _backend(request.param)


@pytest.fixture(params=["eager", "compile", "native"])
def any_backend(request):
    """As ``backend``, with ``compile`` in the default run."""
    return _backend(request.param)


@pytest.fixture(params=["eager", "compile"])
def any_torch_backend(request):
    """As ``torch_backend``, with ``compile`` in the default run."""
    return _backend(request.param)


@pytest.fixture(scope="package")
def built_kernel(package_kernel_cache):
    """The foveal kernel (h=3, n=4) built in the package's cache folder: ``(kernel, .so path, manifest path)``."""
    if not has_compiler():
        pytest.skip(NO_COMPILER)
    kernel = native.load_exponential_kernel(3, 4)
    assert isinstance(kernel, native.ExponentialKernel), "the kernel must build where a compiler is found"
    return kernel, kernel.path, kernel.path.with_suffix(".json")


class FastBuild:
    """What ``fast_build`` did: ``calls`` (the output paths "compiled"); ``payload`` (bytes) written instead of
    the built kernel where set."""

    def __init__(self, good):
        self.good, self.calls, self.payload = good, [], None


@pytest.fixture
def fast_build(monkeypatch, built_kernel):
    """The compiler replaced by a copy of the built kernel (same key, so the same file names): the cache logic
    runs, the compiler does not (other commands run as usual)."""
    fake = FastBuild(built_kernel[1])
    real_run = subprocess.run

    def run(args, **kw):
        if isinstance(args, list) and args[0] == native._compiler() and "-o" in args:
            out = args[args.index("-o") + 1]
            if fake.payload is None:
                shutil.copyfile(fake.good, out)
            else:
                with open(out, "wb") as f:
                    f.write(fake.payload)
            fake.calls.append(out)
            return subprocess.CompletedProcess(args, 0, "", "")
        return real_run(args, **kw)

    monkeypatch.setattr(native.subprocess, "run", run)
    return fake


def copy_cached(built_kernel, folder):
    """Copy the built kernel and its manifest into ``folder`` (a path this process has never loaded)."""
    os.makedirs(folder, mode=0o700, exist_ok=True)
    _, so, manifest = built_kernel
    shutil.copyfile(so, folder / so.name)
    shutil.copyfile(manifest, folder / manifest.name)
    os.chmod(folder / so.name, 0o700)
    os.chmod(folder / manifest.name, 0o600)
    return folder / so.name, folder / manifest.name
