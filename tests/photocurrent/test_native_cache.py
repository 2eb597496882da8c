"""The native kernel's cache (retinatorch.photocurrent.native): private folders, refusal of unsafe ones, the
manifest checked before loading, one rebuild of a stale or corrupt kernel, the fallback to the torch path.

Most tests copy the kernel built once for the package (conftest ``built_kernel``) into their own ``tmp_path``
(a path never loaded in this process) and stand a copy in for the compiler (``fast_build``); one rebuild is
real. Reference: the eager torch path, which the other tests hold to LSODA.
"""

import json
import os
import stat
import subprocess
import tempfile
import warnings
from pathlib import Path

import pytest
import torch

import retinatorch as rt
from retinatorch.photocurrent import native
from retinatorch.photocurrent.native import ExponentialKernel, kernel_cache_dir, load_exponential_kernel
from retinatorch.photocurrent.solvers import exponential_integrate

from .conftest import copy_cached


def _rate():
    # small steps only (no step redone with substeps), so the kernel equals eager to round-off
    rate = torch.logspace(1, 6, 5, dtype=torch.float64).reshape(1, 1, 5).repeat(1, 40, 1)
    rate[:, 10:] *= 1.05
    return rate


def _eager(rate):
    return rt.PhotocurrentODE("foveal", backend="eager")(rate, dt_s=1e-3)


def _with_kernel(kernel, rate):
    rhs = rt.PhotocurrentODE("foveal", backend="eager").rhs
    return exponential_integrate(rhs, rhs.steady_state(rate[:, 0]), rate, 1e-3, time_dim=1, native=kernel)


def _mode(path):
    return stat.S_IMODE(os.lstat(path).st_mode)


class TestFolder:
    def test_resolution_order(self, monkeypatch, tmp_path):
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path / "explicit"))
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
        assert kernel_cache_dir() == tmp_path / "explicit"
        monkeypatch.delenv("RETINATORCH_CACHE_DIR")
        assert kernel_cache_dir() == tmp_path / "xdg" / "retinatorch"
        monkeypatch.delenv("XDG_CACHE_HOME")
        monkeypatch.setenv("HOME", str(tmp_path / "home"))
        assert kernel_cache_dir() == tmp_path / "home" / ".cache" / "retinatorch"
        monkeypatch.setattr(native.os.path, "expanduser", lambda p: p)  # no HOME, no password entry
        assert kernel_cache_dir() is None

    def test_created_private_with_its_parents(self, monkeypatch, tmp_path):
        folder = tmp_path / "a" / "b" / "cache"
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(folder))
        assert native._cache_folder() == (folder, None)
        for p in (tmp_path / "a", tmp_path / "a" / "b", folder):
            assert _mode(p) == 0o700, p

    def test_built_files_private_with_manifest(self, monkeypatch, tmp_path, fast_build):
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path))
        kernel = load_exponential_kernel(3, 4)
        assert isinstance(kernel, ExponentialKernel) and len(fast_build.calls) == 1
        manifest = json.loads(kernel.path.with_suffix(".json").read_text())
        assert manifest == {
            "kernel_version": native.KERNEL_VERSION,
            "sha256": native._sha256(kernel.path),
            "key": kernel.path.stem.rsplit("_", 1)[1],
        }
        assert _mode(kernel.path) & 0o077 == 0 and _mode(kernel.path.with_suffix(".json")) & 0o022 == 0
        assert sorted(os.listdir(tmp_path)) == sorted([kernel.path.name, kernel.path.with_suffix(".json").name])

    def test_no_home_uses_a_private_process_folder(self, monkeypatch, fast_build):
        # no usable home and no variables: a fresh tempfile.mkdtemp folder for this process, never a
        # predictable /tmp/retinatorch-UID (which another user could create first)
        for var in ("RETINATORCH_CACHE_DIR", "XDG_CACHE_HOME", "HOME"):
            monkeypatch.delenv(var, raising=False)
        monkeypatch.setattr(native.os.path, "expanduser", lambda p: p)
        kernel = load_exponential_kernel(3, 4)
        assert isinstance(kernel, ExponentialKernel)
        folder = kernel.path.parent
        assert folder.parent == Path(tempfile.gettempdir()) and folder.name.startswith("retinatorch-")
        assert folder.name != f"retinatorch-{os.getuid()}" and _mode(folder) == 0o700
        assert os.lstat(folder).st_uid == os.getuid()
        assert load_exponential_kernel(3, 4).path.parent == folder  # one folder per process


class TestRefused:
    """Unsafe folders and files: a warning, and the layer runs the torch path (same currents as eager)."""

    def _refused(self, match):
        rate = _rate()
        ode = rt.PhotocurrentODE("foveal")  # auto: silent about its fallbacks, not about these
        with pytest.warns(RuntimeWarning, match=match):
            out = ode(rate, dt_s=1e-3)
        assert ode.backend_in_use == "eager"
        torch.testing.assert_close(out, _eager(rate), rtol=0, atol=0)

    def test_group_writable_folder(self, monkeypatch, tmp_path):
        folder = tmp_path / "cache"
        folder.mkdir()
        os.chmod(folder, 0o770)
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(folder))
        self._refused("cache is refused.*group- or world-writable")
        assert os.listdir(folder) == []  # nothing built there

    def test_symlinked_folder(self, monkeypatch, tmp_path):
        (tmp_path / "real").mkdir(mode=0o700)
        (tmp_path / "link").symlink_to(tmp_path / "real")
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path / "link"))
        self._refused("symbolic link")

    def test_folder_of_another_user(self, monkeypatch, tmp_path):
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path))
        monkeypatch.setattr(native.os, "getuid", lambda: os.lstat(tmp_path).st_uid + 1)
        self._refused("owned by uid")

    def test_file_of_another_user(self, monkeypatch, tmp_path, built_kernel):
        # the folder is ours, the cached .so is not (lstat reports another owner for that file only)
        so, _ = copy_cached(built_kernel, tmp_path)
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path))
        real_lstat = os.lstat

        def lstat(path, *a, **kw):
            st = real_lstat(path, *a, **kw)
            if os.fspath(path) == str(so):
                fields = list(st[:10])
                fields[4] = st.st_uid + 1
                return os.stat_result(fields)
            return st

        monkeypatch.setattr(native.os, "lstat", lstat)
        self._refused(f"{so.name} is owned by uid")

    def test_group_writable_file(self, monkeypatch, tmp_path, built_kernel):
        _, manifest = copy_cached(built_kernel, tmp_path)
        os.chmod(manifest, 0o664)
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path))
        self._refused(f"{manifest.name} is group- or world-writable")

    def test_symlinked_file(self, monkeypatch, tmp_path, built_kernel):
        so, _ = copy_cached(built_kernel, tmp_path)
        os.replace(so, tmp_path / "elsewhere.so")
        so.symlink_to(tmp_path / "elsewhere.so")
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path))
        self._refused(f"{so.name} is a symbolic link")


class TestRebuilt:
    """A stale or corrupt cached kernel is rebuilt once (never loaded first), with no warning."""

    def _rebuilt(self, monkeypatch, tmp_path, builds, expected_builds=1):
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            kernel = load_exponential_kernel(3, 4)
        assert isinstance(kernel, ExponentialKernel) and len(builds) == expected_builds
        manifest = json.loads(kernel.path.with_suffix(".json").read_text())
        assert manifest["kernel_version"] == native.KERNEL_VERSION
        assert manifest["sha256"] == native._sha256(kernel.path)
        rate = _rate()
        with torch.no_grad():
            ours = _with_kernel(kernel, rate)
        torch.testing.assert_close(ours, _eager(rate), rtol=0, atol=1e-9)
        return kernel

    def test_intact_cache_not_rebuilt(self, monkeypatch, tmp_path, built_kernel, fast_build):
        copy_cached(built_kernel, tmp_path)
        self._rebuilt(monkeypatch, tmp_path, fast_build.calls, expected_builds=0)

    def test_truncated_so(self, monkeypatch, tmp_path, built_kernel):
        # a real rebuild (the compiler runs): half the file is gone, so its sha256 differs from the manifest's
        so, _ = copy_cached(built_kernel, tmp_path)
        size = so.stat().st_size
        with open(so, "r+b") as f:
            f.truncate(size // 2)
        builds = []
        real_build = native._build
        monkeypatch.setattr(native, "_build", lambda *a: (builds.append(a), real_build(*a)))
        self._rebuilt(monkeypatch, tmp_path, builds)

    def test_garbage_so_with_matching_manifest(self, monkeypatch, tmp_path, built_kernel, fast_build):
        # the manifest vouches for a file that is no library: the load fails, one rebuild
        so, manifest = copy_cached(built_kernel, tmp_path)
        so.write_bytes(b"not an ELF file" * 100)
        info = json.loads(manifest.read_text())
        manifest.write_text(json.dumps({**info, "sha256": native._sha256(so)}))
        self._rebuilt(monkeypatch, tmp_path, fast_build.calls)

    def test_missing_symbols(self, monkeypatch, tmp_path, built_kernel, fast_build, needs_compiler):
        # a library with the right version and a matching manifest but no entry points: loaded, refused,
        # rebuilt, and the rebuilt one loaded (under another spelling of the path: the loader keeps the first)
        so, manifest = copy_cached(built_kernel, tmp_path)
        src = tmp_path / "stub.cpp"
        src.write_text(f'extern "C" int retinatorch_kernel_version() {{ return {native.KERNEL_VERSION}; }}\n')
        stub = tmp_path / "stub.so"
        proc = subprocess.run(
            ["sh", "-c", f'"{native._compiler()}" -shared -fPIC "{src}" -o "{stub}"'], capture_output=True, text=True
        )  # through sh: fast_build lets it run
        assert proc.returncode == 0, proc.stderr
        os.replace(stub, so)
        info = json.loads(manifest.read_text())
        manifest.write_text(json.dumps({**info, "sha256": native._sha256(so)}))
        kernel = self._rebuilt(monkeypatch, tmp_path, fast_build.calls)
        assert kernel.constants_layout == native._constants_layout()

    @pytest.mark.parametrize("text", ["not json {", "[1, 2]", "", '{"kernel_version": 5}'])
    def test_bad_manifest(self, monkeypatch, tmp_path, built_kernel, fast_build, text):
        _, manifest = copy_cached(built_kernel, tmp_path)
        manifest.write_text(text)
        self._rebuilt(monkeypatch, tmp_path, fast_build.calls)

    def test_missing_manifest(self, monkeypatch, tmp_path, built_kernel, fast_build):
        _, manifest = copy_cached(built_kernel, tmp_path)
        manifest.unlink()
        self._rebuilt(monkeypatch, tmp_path, fast_build.calls)

    def test_manifest_of_another_version(self, monkeypatch, tmp_path, built_kernel, fast_build):
        _, manifest = copy_cached(built_kernel, tmp_path)
        info = json.loads(manifest.read_text())
        manifest.write_text(json.dumps({**info, "kernel_version": native.KERNEL_VERSION - 1}))
        self._rebuilt(monkeypatch, tmp_path, fast_build.calls)

    def test_failed_rebuild_falls_back(self, monkeypatch, tmp_path, built_kernel, fast_build):
        # the rebuild gives a broken file again: a warning (warn=True), None, and the layer runs eagerly
        so, _ = copy_cached(built_kernel, tmp_path)
        so.write_bytes(b"\0" * 64)
        fast_build.payload = b"\0" * 64
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path))
        with pytest.warns(RuntimeWarning, match="rebuilt in .* is unusable"):
            assert load_exponential_kernel(3, 4) is None
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # auto: silent
            assert load_exponential_kernel(3, 4, warn=False) is None
            ode = rt.PhotocurrentODE("foveal")
            rate = _rate()
            out = ode(rate, dt_s=1e-3)
        assert ode.backend_in_use == "eager"
        torch.testing.assert_close(out, _eager(rate), rtol=0, atol=0)

    def test_compiler_error_not_retried(self, monkeypatch, tmp_path):
        # a compiler that fails: one try, a warning naming it, None
        script = tmp_path / "cxx"
        script.write_text("#!/bin/sh\necho broken >&2\nexit 3\n")
        script.chmod(0o700)
        monkeypatch.setenv("CXX", str(script))
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path / "cache"))
        with pytest.warns(RuntimeWarning, match="exited with 3: broken"):
            assert load_exponential_kernel(3, 4) is None
        assert [p for p in os.listdir(tmp_path / "cache")] == []  # no partial files left
