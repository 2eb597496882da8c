"""The on-disk cache of deterministic derived tensors (issue #15: construction in well under a second).

References: the same computation with the cache off (results must be identical, bit for bit); the files it
writes (a corrupt one must be recomputed, an unsafe folder must not be used). Issue #27 §1: a file that fails
verification (flipped bytes, truncated, re-saved with other values, another user's, a link) is moved aside, named
in one CacheIntegrityWarning, and recomputed; two processes can fill one cache at once.
"""

import hashlib
import io
import math
import os

import numpy as np
import pytest
import scipy
import torch

import retinatorch as rt
from retinatorch import diskcache
from retinatorch.mosaic import lattice
from retinatorch.optics import wavefront_optics


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path))
    diskcache.set_disk_cache_enabled(True)
    yield tmp_path / "derived"
    diskcache.set_disk_cache_enabled(False)


def _fail(*args, **kwargs):
    raise AssertionError("recomputed although cached")


def test_mosaic_is_cached_bit_for_bit(cache, monkeypatch):
    a = rt.ConeMosaic.generate(size_deg=0.3, center_deg=(1.0, 0.0), seed=3)
    assert len(list(cache.glob("mosaic-*.pt"))) == 1
    monkeypatch.setattr(lattice, "_relax", _fail)  # a second build must not generate again
    b = rt.ConeMosaic.generate(size_deg=0.3, center_deg=(1.0, 0.0), seed=3)
    for name in ("positions_deg", "cone_types", "aperture_diameter_um", "spacing_um", "eccentricity_deg"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert b.seed == 3 and b.size_deg == a.size_deg
    with pytest.raises(AssertionError, match="recomputed"):  # another seed is another key
        rt.ConeMosaic.generate(size_deg=0.3, center_deg=(1.0, 0.0), seed=4)


def test_psf_is_cached_without_building_the_pupil_grid(cache, monkeypatch):
    kw = dict(wavelengths_nm=torch.tensor([450.0, 550.0, 650.0]), pixel_size_deg=1 / 60)
    ref = rt.WavefrontOptics(**kw).psf()
    diskcache.set_disk_cache_enabled(False)
    fresh = rt.WavefrontOptics(**kw).psf()
    diskcache.set_disk_cache_enabled(True)
    assert torch.equal(ref, fresh)
    monkeypatch.setattr(wavefront_optics, "pupil_sampling", _fail)
    assert torch.equal(rt.WavefrontOptics(**kw).psf(), ref)
    with pytest.raises(AssertionError, match="recomputed"):  # other coefficients: computed
        rt.WavefrontOptics(**kw, defocus_diopters=0.25).psf()


def test_sampling_matrices_are_cached(cache):
    m = rt.ConeMosaic.generate(size_deg=0.2, seed=0)
    wl = torch.tensor([450.0, 550.0, 650.0])
    kw = dict(wavelengths_nm=wl, pixel_size_deg=1 / 60, image_size=(16, 16))
    x = torch.rand(2, 3, 16, 16, dtype=torch.float64) * 1e17
    a = rt.ConeMosaicSampling(m, **kw)(x)
    assert {p.name.split("-")[0] for p in cache.glob("*.pt")} >= {"mosaic", "points", "csr"}
    b = rt.ConeMosaicSampling(m, **kw)(x)
    diskcache.set_disk_cache_enabled(False)
    c = rt.ConeMosaicSampling(m, **kw)(x)
    assert torch.equal(a, b) and torch.equal(a, c)


def test_corrupt_files_are_recomputed(cache):
    a = rt.ConeMosaic.generate(size_deg=0.2, seed=1)
    (path,) = cache.glob("mosaic-*.pt")
    path.write_bytes(path.read_bytes()[:100])  # truncated
    with pytest.warns(diskcache.CacheIntegrityWarning, match=path.name):
        b = rt.ConeMosaic.generate(size_deg=0.2, seed=1)
    assert torch.equal(a.positions_deg, b.positions_deg)
    assert _stored(path)["positions_deg"].shape == a.positions_deg.shape  # rewritten whole


def test_disabled_and_unsafe_folders_write_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path))
    diskcache.set_disk_cache_enabled(False)
    rt.ConeMosaic.generate(size_deg=0.2, seed=2)
    assert not (tmp_path / "derived").exists()
    diskcache.set_disk_cache_enabled(True)
    try:
        (tmp_path / "derived").mkdir(mode=0o700)
        os.chmod(tmp_path / "derived", 0o777)  # world-writable: another user could plant files
        assert diskcache.disk_cache_folder() is None
        rt.ConeMosaic.generate(size_deg=0.2, seed=2)
        assert not list((tmp_path / "derived").iterdir())
    finally:
        diskcache.set_disk_cache_enabled(False)
    with pytest.raises(TypeError, match="bool"):
        diskcache.set_disk_cache_enabled(1)


def test_keys_follow_the_inputs_and_the_version(monkeypatch):
    k = diskcache.key_of("x", {"a": torch.ones(3), "b": 0.1})
    assert k == diskcache.key_of("x", {"b": 0.1, "a": torch.ones(3)})
    assert k != diskcache.key_of("x", {"a": torch.ones(3), "b": math.nextafter(0.1, 1.0)})  # one ulp
    assert k != diskcache.key_of("x", {"a": torch.ones(3, dtype=torch.float64), "b": 0.1})
    assert k != diskcache.key_of("y", {"a": torch.ones(3), "b": 0.1})
    env = diskcache.key_environment()
    assert env["retinatorch"] == rt.__version__ and env["torch"] == str(torch.__version__)
    assert env["numpy"] == np.__version__ and env["scipy"] == scipy.__version__
    for library in ("numpy", "scipy", "torch"):  # another NumPy, SciPy or torch: another key
        other = tuple((name, v + "-other" if name == library else v) for name, v in diskcache._library_versions())
        with monkeypatch.context() as m:
            m.setattr(diskcache, "_library_versions", lambda other=other: other)
            assert k != diskcache.key_of("x", {"a": torch.ones(3), "b": 0.1}), library
    assert k == diskcache.key_of("x", {"a": torch.ones(3), "b": 0.1})
    monkeypatch.setattr(diskcache, "__version__", "0.0.0-other")  # another release: another key
    assert k != diskcache.key_of("x", {"a": torch.ones(3), "b": 0.1})


def test_colour_science_tables_are_cached(cache, monkeypatch):
    # `import colour` costs ~2 s (it imports matplotlib and scipy): its tables are read from the cache after the
    # first use, keyed by colour-science's version, and equal the library's values exactly
    from retinatorch.datasets import cie

    wl = torch.tensor([450.0, 555.0, 700.0])
    ref = (cie.d65(wl), cie.cie1931_cmfs(wl), cie.srgb_rgb_to_xyz_matrix())
    monkeypatch.setattr(cie, "_colour", _fail)
    again = (cie.d65(wl), cie.cie1931_cmfs(wl), cie.srgb_rgb_to_xyz_matrix())
    for a, b in zip(ref, again):
        assert torch.equal(a, b)
    with pytest.raises(AssertionError, match="recomputed"):  # another table is a miss
        cie.stockman_sharpe_2deg_fundamentals(wl)


def test_readable_but_wrong_files_are_recomputed(cache):
    # a file torch.load reads but that holds another entry (swapped) or nothing (emptied) is not trusted: each
    # file records its key and its entry names
    a = rt.ConeMosaic.generate(size_deg=0.2, seed=5)
    b = rt.ConeMosaic.generate(size_deg=0.2, seed=6)
    pa, pb = sorted(cache.glob("mosaic-*.pt"))
    data_a, data_b = pa.read_bytes(), pb.read_bytes()
    pa.write_bytes(data_b)
    pb.write_bytes(data_a)  # swapped
    with pytest.warns(diskcache.CacheIntegrityWarning, match="another entry"):
        assert torch.equal(rt.ConeMosaic.generate(size_deg=0.2, seed=5).positions_deg, a.positions_deg)
    with pytest.warns(diskcache.CacheIntegrityWarning, match="another entry"):
        assert torch.equal(rt.ConeMosaic.generate(size_deg=0.2, seed=6).positions_deg, b.positions_deg)
    for p in cache.glob("mosaic-*.pt"):
        torch.save({}, p)  # emptied
    with pytest.warns(diskcache.CacheIntegrityWarning, match="not a file of this cache"):
        assert torch.equal(rt.ConeMosaic.generate(size_deg=0.2, seed=5).positions_deg, a.positions_deg)


def test_mosaic_to_image_tables_are_cached(cache, monkeypatch):
    # issue #15: MosaicToImage took 1-40 s to build (a Delaunay triangulation per cone type); the second build of
    # the same mosaic and grid reads its tables, bit for bit, and another grid is another key
    from retinatorch.mosaic import to_image

    m = rt.ConeMosaic.generate(size_deg=0.3, center_deg=(1.0, 0.0), seed=3)
    a = rt.MosaicToImage(m, 24)
    assert len(list(cache.glob("mosaic_to_image-*.pt"))) == 1
    monkeypatch.setattr(to_image, "_interpolation_tables", _fail)
    b = rt.MosaicToImage(m, 24)
    assert torch.equal(a.neighbour_index, b.neighbour_index) and torch.equal(a.neighbour_weight, b.neighbour_weight)
    with pytest.raises(AssertionError, match="recomputed"):
        rt.MosaicToImage(m, 24, mode="single")
    with pytest.raises(AssertionError, match="recomputed"):
        rt.MosaicToImage(m, 24, pixel_size_deg=0.01)


# ---------------------------------------------------------------- verification on load (issue #27 §1)
#
# The reference for every case below is the same computation with nothing cached (a fresh build): a file that
# fails verification must be moved aside into corrupt/, named in exactly one CacheIntegrityWarning, and recomputed;
# the value returned must equal the fresh build bit for bit, and the rewritten entry must then be read back without
# a build or a warning.

KIND = "verify"
INPUTS = {"case": 1}
#: A small WavefrontOptics (two wavelengths, 2 arcmin pixels, 15 x 15 PSFs): about 0.2 s a build
SMALL_OPTICS = dict(
    wavelengths_nm=torch.tensor([500.0, 600.0]), pixel_size_deg=1 / 30, psf_radius_factor=8.0, max_fine_samples=256
)


def _stored(path) -> dict:
    """What a cache file holds after its 64-byte header (the layout the module docstring gives)."""
    return torch.load(io.BytesIO(path.read_bytes()[64:]), weights_only=True)


def _forge(value: dict, path) -> None:
    """Write ``value`` with ``torch.save`` under a valid header (magic, SHA-256 and length of the payload): a re-save
    that even recomputes the file's checksum, so that only the content digest inside can catch it."""
    buf = io.BytesIO()
    torch.save(value, buf)
    payload = buf.getvalue()
    header = b"RETINATORCH-DC2\n" + hashlib.sha256(payload).digest() + len(payload).to_bytes(8, "little") + bytes(8)
    path.write_bytes(header + payload)


def _truth() -> dict:
    g = torch.Generator().manual_seed(27)
    return {"x": torch.randn(16, generator=g, dtype=torch.float64), "n": torch.arange(5)}


class _Counting:
    """A build that counts its calls."""

    def __init__(self):
        self.calls = 0

    def __call__(self):
        self.calls += 1
        return _truth()


def _equal(a: dict, b: dict) -> bool:
    return set(a) == set(b) and all(a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in a)


def _entry(cache):
    """Store the small entry and return its path and bytes."""
    diskcache.cached(KIND, INPUTS, _truth)
    (path,) = cache.glob(f"{KIND}-*.pt")
    return path, path.read_bytes()


def _load_checked(cache, path):
    """``cached`` once, returning (value, builds, integrity warnings)."""
    import warnings

    build = _Counting()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        value = diskcache.cached(KIND, INPUTS, build)
    found = [w for w in caught if issubclass(w.category, diskcache.CacheIntegrityWarning)]
    return value, build.calls, found


def _assert_detected(cache, path, value, calls, found):
    assert _equal(value, _truth())
    assert calls == 1, "a damaged entry must be recomputed"
    assert len(found) == 1 and path.name in str(found[0].message), [str(w.message) for w in found]
    assert (cache / "corrupt" / f"{path.name}.corrupt").is_file(), "the damaged file must be moved aside"
    again, calls, found = _load_checked(cache, path)  # the recomputed entry is stored whole and verifies
    assert _equal(again, _truth()) and calls == 0 and not found


def test_entries_record_kind_key_names_and_digest(cache):
    path, data = _entry(cache)
    # the header, checked with hashlib on the bytes as written
    assert data[:16] == b"RETINATORCH-DC2\n" and data[56:64] == bytes(8)
    assert data[16:48] == hashlib.sha256(data[64:]).digest() and int.from_bytes(data[48:56], "little") == len(data) - 64
    stored = _stored(path)
    key = diskcache.key_of(KIND, INPUTS)
    assert path.name == f"{KIND}-{key}.pt"
    assert stored["__kind__"] == KIND and stored["__key__"] == key and stored["__names__"] == ["n", "x"]
    assert stored["__format__"] == diskcache.ENTRY_FORMAT and len(stored["__digest__"]) == 64
    assert stored["__environment__"]["retinatorch"] == rt.__version__
    assert _equal({k: stored[k] for k in ("n", "x")}, _truth())
    with pytest.raises(ValueError, match="reserved"):
        diskcache.cached(KIND, {"case": 2}, lambda: {"__key__": torch.ones(1)})


def test_byte_flips_are_detected(cache):
    # one bit flipped at a time, at bytes spread over the whole file (header, zip structure and padding, pickled
    # records) and inside the tensor: each is detected (moved aside, one warning, recomputed) before anything is
    # parsed. (A sweep of all 2405 bytes of this file, one flip each, found every one; this samples 87 of them.)
    path, data = _entry(cache)
    x_bytes = _truth()["x"].numpy().tobytes()
    start = data.find(x_bytes)
    assert start > 0 and data.find(x_bytes, start + 1) == -1
    header, body, tensor = range(0, 64, 5), range(64, len(data), 41), range(start, start + len(x_bytes), 8)
    for pos in sorted({*header, *body, *tensor, len(data) - 1}):
        flipped = bytearray(data)
        flipped[pos] ^= 1 << (pos % 8)
        path.write_bytes(bytes(flipped))
        value, calls, found = _load_checked(cache, path)
        assert _equal(value, _truth()), pos
        assert calls == 1 and len(found) == 1, f"a flip at byte {pos} of {len(data)} was not detected"
        assert (cache / "corrupt" / f"{path.name}.corrupt").read_bytes() == bytes(flipped)
        assert path.read_bytes() != bytes(flipped)  # replaced by the recomputed entry
        path.write_bytes(data)
    # the damage of issue #27: four bytes written into the tensor
    damaged = bytearray(data)
    damaged[start + 4 : start + 8] = b"\xff\xff\xff\xff"  # the high half of the first float64: a NaN
    path.write_bytes(bytes(damaged))
    _assert_detected(cache, path, *_load_checked(cache, path))
    path.write_bytes(data + b"\0")  # appended to
    _assert_detected(cache, path, *_load_checked(cache, path))


@pytest.mark.parametrize("keep", [0, 1, 30, 0.5, -1])
def test_truncated_files_are_detected(cache, keep):
    path, data = _entry(cache)
    n = int(len(data) * keep) if isinstance(keep, float) else (keep if keep >= 0 else len(data) + keep)
    path.write_bytes(data[:n])
    _assert_detected(cache, path, *_load_checked(cache, path))


def test_resaved_entries_are_detected(cache):
    # issue #27: tensors re-saved x2 under the same file name gave doubled excitations. A plain torch.save (with or
    # without the records) has no header; one that even writes a valid header fails the content digest
    path, _ = _entry(cache)
    stored = _stored(path)
    doubled = {k: (v * 2 if k in ("n", "x") else v) for k, v in stored.items()}
    torch.save(doubled, path)
    _assert_detected(cache, path, *_load_checked(cache, path))
    torch.save({k: 2 * v for k, v in _truth().items()}, path)
    _assert_detected(cache, path, *_load_checked(cache, path))
    _forge(doubled, path)
    value, calls, found = _load_checked(cache, path)
    assert "do not match their digest" in str(found[0].message)
    _assert_detected(cache, path, value, calls, found)
    stored = _stored(path)  # the whole entry, only the dtype changed: caught by the digest
    _forge(dict(stored, x=stored["x"].float()), path)
    _assert_detected(cache, path, *_load_checked(cache, path))
    _forge(dict(stored, x=stored["x"].requires_grad_()), path)  # a flag the digest does not cover: refused
    _assert_detected(cache, path, *_load_checked(cache, path))


def test_files_others_could_write_are_not_read(cache):
    path, data = _entry(cache)
    os.chmod(path, 0o666)  # writable by others
    _assert_detected(cache, path, *_load_checked(cache, path))
    target = cache.parent / "elsewhere.pt"
    sound = path.read_bytes()
    target.write_bytes(sound)
    path.unlink()
    os.symlink(target, path)  # a symbolic link (to a sound entry) is not followed
    _assert_detected(cache, path, *_load_checked(cache, path))
    assert target.read_bytes() == sound  # the link's target is left alone
    assert (cache / "corrupt" / f"{path.name}.corrupt").is_symlink()


@pytest.mark.skipif(not hasattr(os, "chown") or not hasattr(os, "getuid"), reason="needs POSIX owners")
def test_files_of_another_user_are_not_read(cache):
    path, _ = _entry(cache)
    try:
        os.chown(path, 65534, 65534)  # nobody; only root may do this
    except (PermissionError, OSError) as e:
        pytest.skip(f"cannot chown a file here: {e}")
    if os.stat(path).st_uid == os.getuid():
        pytest.skip("chown had no effect")
    value, calls, found = _load_checked(cache, path)
    assert "owned by uid 65534" in str(found[0].message)
    _assert_detected(cache, path, value, calls, found)


@pytest.mark.parametrize("kind", ["psf", "qe", "csr"])
def test_tables_resaved_doubled_do_not_double_the_result(cache, kind):
    # issue #27: a PSF, quantal-efficiency or sampling table re-saved x2 under its own file name doubled the
    # excitations. The reference: the same layers with the cache off.
    wl = torch.tensor([450.0, 550.0, 650.0])
    if kind == "psf":
        make = lambda: rt.WavefrontOptics(**SMALL_OPTICS).psf()  # noqa: E731
    else:
        m = rt.ConeMosaic.generate(size_deg=0.2, seed=0)
        x = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 1e17
        make = lambda: rt.ConeMosaicSampling(m, wavelengths_nm=wl, pixel_size_deg=1 / 60, image_size=(16, 16))(x)  # noqa: E731
    ref = make()
    (path,) = cache.glob(f"{kind}-*.pt")
    stored = _stored(path)
    doubled = {k: v * 2 if isinstance(v, torch.Tensor) and v.is_floating_point() else v for k, v in stored.items()}
    for resave in (torch.save, _forge):  # a plain re-save, and one under a valid header
        resave(doubled, path)
        with pytest.warns(diskcache.CacheIntegrityWarning, match=path.name):
            again = make()
        assert torch.equal(again, ref)
    diskcache.set_disk_cache_enabled(False)
    assert torch.equal(make(), ref)


def _race_entry(i: int) -> dict:
    return {"x": torch.full((256,), float(i)), "n": torch.arange(i)}


def _fill(folder: str, n: int, barrier, results) -> None:
    """One process of test_two_processes_fill_one_cache: fill the cache with entries 0..n-1, then read them back in
    reverse; report whether every value was right, the warnings seen and the builds of the second pass."""
    import warnings

    os.environ["RETINATORCH_CACHE_DIR"] = folder
    diskcache.set_disk_cache_enabled(True)
    barrier.wait()
    ok, rebuilt = True, []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for i in range(n):
            v = diskcache.cached("race", {"i": i}, lambda i=i: _race_entry(i))
            ok &= _equal(v, _race_entry(i))
        for i in reversed(range(n)):  # every entry is stored by now, by this process or the other
            v = diskcache.cached("race", {"i": i}, lambda i=i: rebuilt.append(i) or _race_entry(i))
            ok &= _equal(v, _race_entry(i))
    results.put((ok, [str(w.message) for w in caught], rebuilt))


def test_two_processes_fill_one_cache(cache):
    # two processes fill the same keys at once, in the same order, so that they build and write the same entries at
    # the same time: each gets the right values, neither sees a damaged file, and every entry verifies afterwards
    import multiprocessing

    try:
        ctx = multiprocessing.get_context("fork")  # the children share the imported modules: no import cost
    except ValueError:
        pytest.skip("needs the fork start method")
    n = 40
    barrier, results = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_fill, args=(str(cache.parent), n, barrier, results)) for _ in range(2)]
    for p in procs:
        p.start()
    got = [results.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(10)
    assert [p.exitcode for p in procs] == [0, 0]
    assert got == [(True, [], []), (True, [], [])]
    assert len(list(cache.glob("race-*.pt"))) == n and not list(cache.glob(".*.tmp"))
    assert not (cache / "corrupt").exists()
    for i in range(n):
        assert _equal(diskcache.cached("race", {"i": i}, _fail), _race_entry(i))


def test_damaged_cached_psf_gives_no_nan(cache):
    # issue #27: four bytes written into a cached psf-*.pt made every later process return NaN. End to end: a
    # WavefrontOptics built on the damaged entry gives the PSF and retinal image of a build with no cache
    kw = SMALL_OPTICS
    x = torch.rand(1, 2, 24, 24, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    rt.WavefrontOptics(**kw).psf()
    (path,) = cache.glob("psf-*.pt")
    data = bytearray(path.read_bytes())
    psf = _stored(path)["psf"]
    start = data.find(psf.numpy().tobytes()[:64])
    assert start > 0
    mid = start + 8 * (psf.numel() // 2)
    data[mid + 4 : mid + 8] = b"\xff\xff\xff\xff"  # a NaN in the middle of the PSFs
    path.write_bytes(bytes(data))
    with pytest.warns(diskcache.CacheIntegrityWarning, match=path.name) as record:
        optics = rt.WavefrontOptics(**kw)
        got_psf, got = optics.psf(), optics(x)
    assert len([w for w in record if issubclass(w.category, diskcache.CacheIntegrityWarning)]) == 1
    diskcache.set_disk_cache_enabled(False)
    fresh = rt.WavefrontOptics(**kw)
    assert bool(torch.isfinite(got).all()) and torch.equal(got_psf, fresh.psf()) and torch.equal(got, fresh(x))
    assert (cache / "corrupt" / f"{path.name}.corrupt").is_file()


def test_pruning_removes_files_moved_aside_first(cache, monkeypatch):
    path, data = _entry(cache)
    path.write_bytes(data[:-1])
    _load_checked(cache, path)
    aside = cache / "corrupt" / f"{path.name}.corrupt"
    assert aside.is_file()
    monkeypatch.setattr(diskcache, "MAX_BYTES", 2 * len(data) + 16)  # room for two entries
    diskcache.cached(KIND, {"case": 3}, _truth)  # writing an entry prunes: the file moved aside goes first
    assert not aside.exists() and path.exists()
