import json
import os
import signal
import stat
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

import retinatorch.evaluate as ev
from retinatorch.evaluate import evaluate, load_image, main, resize_image

# A 16 px, 0.25 deg preset: the same code path as the shipped presets at a fraction of the cost.
TINY = dict(image_size=16, field_of_view_deg=0.25)
_FRONT_ENDS = {}


@pytest.fixture(autouse=True)
def tiny_preset(monkeypatch):
    """Adds the "tiny" preset and builds each front end once per session: the build (optics plan, mosaic) is
    most of a small run's time, and it is deterministic (seeded mosaic), so a shared one computes the same."""
    monkeypatch.setitem(ev.PRESETS, "tiny", TINY)
    real = ev._build_front_end

    def cached(cfg, device):
        key = (json.dumps(cfg, sort_keys=True), str(device))
        if key not in _FRONT_ENDS:
            _FRONT_ENDS[key] = real(cfg, device)
        return _FRONT_ENDS[key]

    monkeypatch.setattr(ev, "_build_front_end", cached)


def quiet(m):
    pass


def run(images, out, **kw):
    kw.setdefault("preset", "tiny")
    kw.setdefault("batch_size", 2)
    kw.setdefault("progress", False)
    kw.setdefault("log", quiet)
    return evaluate(images, out, **kw)


def load(out):
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


# The CLI in a fresh process with the tiny preset and, for the kill tests, a pause before each batch.
RUNNER = """
import sys, time
import retinatorch.evaluate as ev
ev.PRESETS["tiny"] = {tiny}
delay = float(sys.argv[1])
if delay:
    real = ev._run_batch
    def slow(*args, **kwargs):
        time.sleep(delay)
        return real(*args, **kwargs)
    ev._run_batch = slow
sys.argv = ["python -m retinatorch", *sys.argv[2:]]
import runpy
runpy.run_module("retinatorch", run_name="__main__")
"""


def runner(tmp_path):
    path = tmp_path / "runner.py"
    path.write_text(RUNNER.format(tiny=repr(TINY)))
    return path


@pytest.fixture
def folder(tmp_path):
    from PIL import Image

    d = tmp_path / "imgs"
    d.mkdir()
    rng = np.random.default_rng(0)
    for i in range(5):
        Image.fromarray((rng.random((40, 50, 3)) * 255).astype(np.uint8)).save(d / f"img{i}.png")
    (d / "broken.png").write_bytes(b"not a png at all")
    return d


def test_folder_with_corrupt_image(folder, tmp_path):
    out = tmp_path / "res.npz"
    logs = []
    summary = run(folder, out, log=logs.append)
    assert summary["processed"] == 5 and summary["failed"] == 1 and summary["images_per_s"] > 0
    assert any("broken.png" in m for m in logs)  # a clear message names the file
    z = load(out)
    assert z["responses"].shape == (5, z["positions_deg"].shape[0])
    assert list(z["names"]) == [f"img{i}.png" for i in range(5)] and list(z["failed"]) == ["broken.png"]
    assert np.isfinite(z["responses"]).all() and (z["responses"] > 0).all()
    assert z["source_shape_px"].tolist() == [[40, 50]] * 5 and str(z["resize"]) == "crop"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["imgs", "res.npz"]  # no .parts, no .lock left
    # the reason names no in-memory object (reruns write the same bytes), and the output is readable by others
    # as a plain open() would make it (mkstemp's 0600 kept it private)
    assert "0x" not in str(z["failed_reasons"][0]) and "BytesIO" not in str(z["failed_reasons"][0])
    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~umask


def _interrupt_after_batches(monkeypatch, n=1):
    real, calls = ev._run_batch, []

    def step(*args, **kwargs):
        calls.append(1)
        if len(calls) > n:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(ev, "_run_batch", step)


def _partial_run(monkeypatch, images, out, n=1, **kw):
    """A run interrupted (Ctrl-C) after ``n`` batches were saved."""
    real = ev._run_batch
    _interrupt_after_batches(monkeypatch, n)
    with pytest.raises(ev.EvaluationInterrupted):
        run(images, out, **kw)
    monkeypatch.setattr(ev, "_run_batch", real)


def test_resume_after_interruption(folder, tmp_path, monkeypatch):
    full = load(run(folder, tmp_path / "res.npz")["out"])
    out = tmp_path / "again.npz"
    _partial_run(monkeypatch, folder, out)
    assert (tmp_path / "again.npz.parts" / "batch-000000.npz").exists() and not out.exists()
    # the first batch (broken.png, img0.png) is saved: the rerun does img1..img4 and retries broken.png
    logs = []
    summary = run(folder, out, log=logs.append)
    assert summary["new"] == 4 and summary["resumed"] == 1 and summary["processed"] == 5
    assert any("resuming from" in m and "1 of 6 images done in 1 saved batch" in m and "5 to do" in m for m in logs)
    assert any(m.startswith("saved 5 images (1 failed)") and "4 new, 1 resumed" in m for m in logs), logs
    z = load(out)
    np.testing.assert_array_equal(z["responses"], full["responses"])  # same front end, same batches: same bits
    assert list(z["names"]) == list(full["names"]) and list(z["failed"]) == ["broken.png"]
    assert not (tmp_path / "again.npz.parts").exists()


def test_unreadable_batch_file_is_moved_aside_and_redone(folder, tmp_path, monkeypatch):
    full = load(run(folder, tmp_path / "ref.npz")["out"])
    out = tmp_path / "res.npz"
    _partial_run(monkeypatch, folder, out, n=2)
    shard = tmp_path / "res.npz.parts" / "batch-000001.npz"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])  # damaged outside the tool (its own writes are atomic)
    logs = []
    s = run(folder, out, log=logs.append)
    assert s["resumed"] == 1 and s["new"] == 4  # batch 0 kept (img0), batch 1 (img1, img2) redone
    assert any("unreadable batch file" in m and "batch-000001.npz" in m and "redone" in m for m in logs), logs
    z = load(out)
    np.testing.assert_array_equal(z["responses"], full["responses"])
    assert list(z["names"]) == list(full["names"])


def test_batches_are_append_only_shards(tmp_path, monkeypatch):
    from PIL import Image

    d = tmp_path / "imgs"
    d.mkdir()
    rng = np.random.default_rng(3)
    for i in range(8):
        Image.fromarray((rng.random((20, 20, 3)) * 255).astype(np.uint8)).save(d / f"im{i}.png")
    real, writes = ev._save_npz_atomic, []

    def measured(path, **arrays):
        real(path, **arrays)
        writes.append((path.name, path.stat().st_size))

    monkeypatch.setattr(ev, "_save_npz_atomic", measured)
    run(d, tmp_path / "r.npz", batch_size=1)
    names = [n for n, _ in writes]
    assert names == [f"batch-{k:06d}.npz" for k in range(8)] + ["r.npz"]  # each file written once
    sizes = np.array([b for n, b in writes[:-1]])
    # every batch writes only its own result (one response vector, one name, one file record), so the bytes per
    # batch stay constant (the names differ by one digit); rewriting the whole progress file made the k-th write
    # about k times the first
    assert sizes.max() <= 1.01 * sizes.min(), sizes
    assert writes[-1][1] > 6 * sizes[0]  # the final file holds all 8


def test_resume_refused_for_another_folder_then_restart(folder, tmp_path, monkeypatch):
    from PIL import Image

    other = tmp_path / "other"
    other.mkdir()
    rng = np.random.default_rng(7)
    for p in folder.iterdir():  # same names, other content
        if p.name != "broken.png":
            Image.fromarray((rng.random((40, 50, 3)) * 255).astype(np.uint8)).save(other / p.name)
    (other / "broken.png").write_bytes(b"not a png at all")
    ref = load(run(other, tmp_path / "ref.npz")["out"])
    out = tmp_path / "res.npz"
    _partial_run(monkeypatch, folder, out)
    before = sorted(p.name for p in (tmp_path / "res.npz.parts").iterdir())
    with pytest.raises(ev.ResumeRefused, match=r"--images \(resolved path\) was '.*imgs', now '.*other'.*--restart"):
        run(other, out)
    assert sorted(p.name for p in (tmp_path / "res.npz.parts").iterdir()) == before  # the progress is kept
    logs = []
    s = run(other, out, restart=True, log=logs.append)
    assert s["new"] == 5 and s["resumed"] == 0 and any("--restart: discarded" in m for m in logs)
    z = load(out)
    np.testing.assert_array_equal(z["names"], ref["names"])
    np.testing.assert_array_equal(z["responses"], ref["responses"])


def test_resume_checks_the_processed_files(folder, tmp_path, monkeypatch):
    out = tmp_path / "res.npz"
    _partial_run(monkeypatch, folder, out)  # img0.png is saved
    img0 = folder / "img0.png"
    original = img0.read_bytes()
    changed = bytearray(original)
    changed[-20] ^= 0xFF  # same size, other content (a new modification time too)
    img0.write_bytes(bytes(changed))
    with pytest.raises(ev.ResumeRefused, match="img0.png changed since it was processed .its SHA-256 differs"):
        run(folder, out)
    img0.write_bytes(original)  # the contents back, with a new modification time: nothing to redo
    os.utime(img0, ns=(time.time_ns(), time.time_ns() + 10**9))
    logs = []
    s = run(folder, out, log=logs.append)
    assert s["resumed"] == 1 and s["new"] == 4
    assert any("1 processed file(s) have a new modification time but the same contents" in m for m in logs), logs

    out2 = tmp_path / "res2.npz"
    _partial_run(monkeypatch, folder, out2)
    img0.write_bytes(original + b"\0")
    with pytest.raises(ev.ResumeRefused, match=f"img0.png changed .*size {len(original)} then, {len(original) + 1}"):
        run(folder, out2)
    # a changed preset or --resize is named too
    with pytest.raises(ev.ResumeRefused, match="--resize was 'crop', now 'pad'"):
        run(folder, out2, resize="pad")


def test_run_killed_before_its_first_save_starts_fresh(folder, tmp_path):
    parts = tmp_path / "res.npz.parts"
    parts.mkdir()  # killed between creating the folder and writing its manifest
    (parts / ".manifest.json.abc.tmp").write_text("{")  # and a cut temporary file
    assert run(folder, tmp_path / "res.npz")["processed"] == 5
    assert not parts.exists()
    parts.mkdir()
    (parts / "batch-000000.npz").write_bytes(b"x")  # batches but no manifest: not guessed at, refused
    with pytest.raises(ev.ResumeRefused, match="manifest.json cannot be read"):
        run(folder, tmp_path / "res.npz")


def test_cli_interrupt_saves_progress_and_resumes(folder, tmp_path, monkeypatch, capsys):
    full = load(run(folder, tmp_path / "ref.npz")["out"])
    out = tmp_path / "res.npz"
    argv = ["evaluate", "--images", str(folder), "--out", str(out), "--preset", "tiny", "--batch-size", "2"]
    argv.append("--no-progress")
    real = ev._run_batch
    _interrupt_after_batches(monkeypatch)
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"interrupted: 2 of 6 images done, progress saved in {tmp_path / 'res.npz.parts'}" in err
    assert "run the same command to resume" in err
    monkeypatch.setattr(ev, "_run_batch", real)
    assert main(argv) == 0
    z = load(out)
    np.testing.assert_array_equal(z["responses"], full["responses"])
    assert list(z["failed"]) == ["broken.png"]


def test_sigkill_mid_run_then_rerun_equals_uninterrupted_run(tmp_path):
    from PIL import Image

    d = tmp_path / "imgs"
    d.mkdir()
    rng = np.random.default_rng(5)
    for i in range(6):
        Image.fromarray((rng.random((20, 24, 3)) * 255).astype(np.uint8)).save(d / f"p{i}.png")
    ref = load(run(d, tmp_path / "ref.npz", batch_size=1)["out"])
    out = tmp_path / "res.npz"
    parts = tmp_path / "res.npz.parts"
    argv = ["evaluate", "--images", str(d), "--out", str(out), "--preset", "tiny", "--batch-size", "1"]
    proc = subprocess.Popen(
        [sys.executable, str(runner(tmp_path)), "0.4", *argv, "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 240
        while len(list(parts.glob("batch-*.npz"))) < 2:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run saved no batch in time"
            time.sleep(0.05)
        # a second process on the same output is refused while the first holds the lock
        with pytest.raises(ValueError, match=f"another evaluate .PID {proc.pid}. is writing this output"):
            run(d, out, batch_size=1)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL and not out.exists()
    assert (tmp_path / "res.npz.lock").read_text().strip() == str(proc.pid)  # stale: its owner is dead
    k = len(list(parts.glob("batch-*.npz")))
    assert 2 <= k < 6
    logs = []
    s = run(d, out, batch_size=1, log=logs.append)
    assert any(f"left by PID {proc.pid}, which no longer holds it" in m for m in logs), logs
    assert any(f"{k} of 6 images done in {k} saved batch(es); {6 - k} to do" in m for m in logs), logs
    assert s["resumed"] == k and s["new"] == 6 - k and s["processed"] == 6
    z = load(out)
    assert list(z["names"]) == [f"p{i}.png" for i in range(6)]
    # the killed process built its own front end: float32 sums may round differently in another process
    np.testing.assert_allclose(z["responses"], ref["responses"], rtol=1e-6)
    assert not parts.exists() and not (tmp_path / "res.npz.lock").exists()


def test_lock_refuses_a_second_run_and_takes_over_a_stale_one(folder, tmp_path, monkeypatch):
    out = tmp_path / "res.npz"
    lock = ev._Lock(tmp_path / "res.npz.lock", quiet)  # another run holding the lock (flock is per open file)
    try:
        with pytest.raises(ValueError, match=f"another evaluate .PID {os.getpid()}."):
            run(folder, out)
    finally:
        lock.release()
    assert not out.exists() and not (tmp_path / "res.npz.parts").exists()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / "res.npz.lock").write_text(f"{dead.pid}\n")  # left behind by a process that is gone
    logs = []
    assert run(folder, out, log=logs.append)["processed"] == 5
    assert any(f"taking over the lock {tmp_path / 'res.npz.lock'} left by PID {dead.pid}" in m for m in logs)
    monkeypatch.setitem(sys.modules, "fcntl", None)  # Windows: no fcntl, said so, and the run goes on
    logs = []
    ev._Lock(tmp_path / "other.lock", logs.append).release()
    assert logs == [
        f"warning: no fcntl on this platform: a second run writing {tmp_path / 'other.lock'} at the same "
        "time is not detected"
    ]


def test_dtype_of_stored_responses(folder, tmp_path):
    r32 = load(run(folder, tmp_path / "a.npz")["out"])["responses"]
    r64 = load(run(folder, tmp_path / "b.npz", dtype="float64")["out"])["responses"]
    r16 = load(run(folder, tmp_path / "c.npz", dtype="float16")["out"])["responses"]
    assert (r32.dtype, r64.dtype, r16.dtype) == (np.float32, np.float64, np.float16)
    np.testing.assert_allclose(r32, r64, rtol=1e-5)  # float32 arithmetic through the front end: ~1e-6 relative
    np.testing.assert_allclose(r16, r32, rtol=2**-11, atol=0)  # rounding to float16: at most half its 2**-10 step


def test_float16_overflow_is_an_error(folder, tmp_path, monkeypatch):
    real = ev._run_batch

    def bright(fe, batch, device, dtype):
        class Scaled:  # responses beyond float16's largest value, 65504
            sampler = fe.sampler

            def __call__(self, x):
                return fe(x) * 1e4

        return real(Scaled(), batch, device, dtype)

    monkeypatch.setattr(ev, "_run_batch", bright)
    with pytest.raises(ValueError, match="--dtype float16 cannot hold these responses .* use --dtype float32"):
        run(folder, tmp_path / "c.npz", dtype="float16")


def test_cli_checks_out_folder_and_device_up_front(folder, tmp_path, capsys):
    out = tmp_path / "missing" / "res.npz"
    assert main(["evaluate", "--images", str(folder), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "does not exist" in err and str(tmp_path / "missing") in err
    assert err.count("\n") == 1  # one line
    if not torch.cuda.is_available():
        argv = ["evaluate", "--images", str(folder), "--out", str(tmp_path / "r.npz"), "--device", "cuda"]
        assert main(argv + ["--no-progress"]) == 2
        err = capsys.readouterr().err
        assert "error:" in err and "CUDA is not available" in err and err.count("\n") == 1
    assert main(["evaluate", "--images", str(folder), "--out", str(tmp_path), "--no-progress"]) == 2
    assert "is a folder" in capsys.readouterr().err
    missing = tmp_path / "no-such-folder"
    assert main(["evaluate", "--images", str(missing), "--out", str(tmp_path / "r.npz"), "--no-progress"]) == 2
    assert f"--images {missing} does not exist" in capsys.readouterr().err
    assert not (tmp_path / "r.npz").exists()


def test_cli_help_lists_options_defaults_and_presets(capsys):
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for name, cfg in ev.PRESETS.items():
        size = cfg["image_size"]
        assert f"{name}: {size}x{size} px, {cfg['field_of_view_deg']:g} deg" in text
    for opt in ("--images", "--out", "--preset", "--batch-size", "--device", "--workers", "--no-progress"):
        assert opt in text
    for opt in ("--resize {crop,pad,stretch}", "--dtype {float32,float64,float16}", "--restart"):
        assert opt in text
    assert "(default: 8)" in text and "(default: cpu)" in text and "(default: 0)" in text
    assert "(default: human-2deg)" in text and "(default: crop)" in text and "(default: float32)" in text
    assert "(default: resume it" in text and "(default: show one)" in text
    assert "pip install 'retinatorch[evaluate]'" in text


def test_missing_pillow_names_the_extra(folder, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "PIL", None)  # `from PIL import Image` now raises ImportError
    argv = ["evaluate", "--images", str(folder), "--out", str(tmp_path / "r.npz"), "--preset", "tiny"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "needs Pillow: pip install 'retinatorch[evaluate]'" in err and err.count("\n") == 1
    with pytest.raises(ImportError, match=r"pip install 'retinatorch\[evaluate\]'"):
        load_image(folder / "img0.png", None, 16)
    np.save(tmp_path / "stack.npy", np.full((2, 16, 16, 3), 0.5))  # .npy stacks need no Pillow
    assert run(tmp_path / "stack.npy", tmp_path / "s.npz")["processed"] == 2


def test_missing_tqdm_says_once_there_is_no_progress_bar(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tqdm", None)
    np.save(tmp_path / "stack.npy", np.full((3, 16, 16, 3), 0.5))
    s = run(tmp_path / "stack.npy", tmp_path / "s.npz", progress=True, batch_size=1)
    assert s["processed"] == 3
    err = capsys.readouterr().err
    assert err.count("no progress bar") == 1 and "tqdm is not installed (pip install 'retinatorch[evaluate]'" in err


def test_npy_stack_and_bad_arguments(tmp_path):
    stack = np.random.default_rng(1).random((3, 16, 16, 3))
    np.save(tmp_path / "stack.npy", stack)
    assert run(tmp_path / "stack.npy", tmp_path / "s.npz")["processed"] == 3
    with pytest.raises(ValueError, match="preset must be one of"):
        evaluate(tmp_path / "stack.npy", tmp_path / "x.npz", preset="owl")
    with pytest.raises(ValueError, match="missing does not exist"):
        run(tmp_path / "missing", tmp_path / "x.npz")
    (tmp_path / "notes.txt").write_text("not images")
    with pytest.raises(ValueError, match="folder of images or a .npy stack"):
        run(tmp_path / "notes.txt", tmp_path / "x.npz")
    for kw, msg in (
        ({"resize": "fit"}, "resize must be one of"),
        ({"dtype": "int8"}, "dtype must be one of"),
        ({"batch_size": 0}, "batch_size must be an integer >= 1"),
        ({"workers": -1}, "workers must be an integer >= 0"),
    ):
        with pytest.raises(ValueError, match=msg):
            run(tmp_path / "stack.npy", tmp_path / "x.npz", **kw)
    with pytest.raises(TypeError, match="batch_size must be an integer, got str"):
        run(tmp_path / "stack.npy", tmp_path / "x.npz", batch_size="2")
    assert not (tmp_path / "x.npz").exists()


def test_cli(folder, tmp_path):
    out = tmp_path / "cli.npz"
    argv = ["evaluate", "--images", str(folder), "--out", str(out), "--preset", "tiny", "--batch-size", "4"]
    r = subprocess.run(
        [sys.executable, str(runner(tmp_path)), "0", *argv, "--no-progress"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "saved 5 images (1 failed)" in r.stdout and "broken.png" in r.stdout and out.exists()
    assert r.stderr == ""  # --no-progress: no bar, no notes


def test_explicit_ranks_write_shards_that_merge_into_the_single_process_output(folder, tmp_path):
    # rank and world_size given (no process group): each call writes its own shard, unmerged
    full = load(run(folder, tmp_path / "one.npz")["out"])
    names = []
    for rank in range(2):
        s = run(folder, tmp_path / "ddp.npz", rank=rank, world_size=2)
        assert (
            s["out"] == str(ev.shard_path(tmp_path / "ddp.npz", rank, 2)) == str(tmp_path / f"ddp.rank{rank}-of-2.npz")
        )
        z = load(s["out"])
        assert int(z["world_size"]) == 2 and int(z["rank"]) == rank
        names.append(list(z["names"]) + list(z["failed"]))
    # sorted: broken.png, img0..img4; rank 0 takes items 0, 2, 4, rank 1 items 1, 3, 5
    assert names == [["img1.png", "img3.png", "broken.png"], ["img0.png", "img2.png", "img4.png"]]
    assert not (tmp_path / "ddp.npz").exists()
    listed = [n for n, _, _ in ev.list_items(folder)]
    m = ev.merge_shards(tmp_path / "ddp.npz", 2, listed, log=quiet)
    assert m == {"processed": 5, "failed": 1, "out": str(tmp_path / "ddp.npz")}
    merged = load(tmp_path / "ddp.npz")
    assert list(merged) == list(full)  # the same keys, in the same order
    for key in full:  # same front end in this process, same per-image computation: the same bits
        np.testing.assert_array_equal(merged[key], full[key], err_msg=key)
    with pytest.raises(ValueError, match="hold 6 items, not the 7 listed"):
        ev.merge_shards(tmp_path / "ddp.npz", 2, [*listed, "extra.png"], log=quiet)
    with pytest.raises(ValueError, match=r"ddp.rank0-of-3.npz of rank 0 is missing"):
        ev.merge_shards(tmp_path / "ddp.npz", 3, listed, log=quiet)


def _fake_group(monkeypatch, rank, world_size, others):
    """torch.distributed as rank ``rank`` of a group sees it, the other ranks' outcomes given by ``others(r, own)``
    (what each rank sends: its error text or None, the digest of its listing, its summary)."""
    d = torch.distributed
    monkeypatch.setattr(d, "is_initialized", lambda: True)
    monkeypatch.setattr(d, "get_rank", lambda: rank)
    monkeypatch.setattr(d, "get_world_size", lambda: world_size)

    def all_gather_object(outcomes, own):
        for r in range(world_size):
            outcomes[r] = own if r == rank else others(r, own)

    monkeypatch.setattr(d, "all_gather_object", all_gather_object)
    monkeypatch.setattr(d, "broadcast_object_list", lambda box, src: None)  # rank 0 sends its own box


def test_a_group_rank_waits_for_the_others_keeps_its_progress_on_their_error_and_merges(folder, tmp_path, monkeypatch):
    # rank 0 of a caller's group (the collectives faked in-process): rank 1's shard comes from an explicit call
    full = load(run(folder, tmp_path / "one.npz")["out"])
    out = tmp_path / "ddp.npz"
    rank1 = run(folder, out, rank=1, world_size=2)
    assert rank1["processed"] == 3 and rank1["failed"] == 0
    _fake_group(monkeypatch, 0, 2, lambda r, own: ("ValueError: disk on fire", own[1], None))
    with pytest.raises(
        ValueError, match=r"rank 1 of 2 failed \(ValueError: disk on fire\); this rank's progress is kept"
    ):
        run(folder, out)
    parts = tmp_path / "ddp.rank0-of-2.npz.parts"
    assert len(list(parts.glob("batch-*.npz"))) == 2 and not out.exists()  # rank 0's 3 items, batches of 2
    assert not list(tmp_path.glob("*.lock"))  # the locks are released
    _fake_group(monkeypatch, 0, 2, lambda r, own: (None, "another listing", rank1))
    with pytest.raises(ValueError, match="the ranks listed different images"):
        run(folder, out)
    logs = []
    _fake_group(monkeypatch, 0, 2, lambda r, own: (None, own[1], rank1))
    s = run(folder, out, log=logs.append)
    # rank 0 resumes its shard: img1, img3 done, broken.png (failed, in each of the 3 runs' batches) retried
    resumed = "2 of 3 images done in 3 saved batch(es); 1 to do (1 of them failed before and is retried)"
    assert any(m.startswith("rank 0 of 2: resuming from") and resumed in m for m in logs), logs
    assert any(m.startswith("rank 0 of 2: merged the 2 shards into") for m in logs), logs
    # the totals over both ranks: rank 0 2 resumed (and broken.png failed again), rank 1 3 new
    assert (s["processed"], s["failed"], s["new"], s["resumed"], s["out"]) == (5, 1, 3, 2, str(out))
    z = load(out)
    assert list(z) == list(full)
    for key in full:  # the same front end in this process: the same bits as the single-process run
        np.testing.assert_array_equal(z[key], full[key], err_msg=key)
    # this rank's own error (the merged output locked by another job) is raised here, after the others were told
    told = []
    _fake_group(monkeypatch, 0, 2, lambda r, own: told.append(own) or (None, own[1], rank1))
    lock = ev._Lock(tmp_path / "ddp.npz.lock", quiet)
    try:
        with pytest.raises(ValueError, match=f"another evaluate .PID {os.getpid()}. is writing this output"):
            run(folder, out)
    finally:
        lock.release()
    assert len(told) == 1 and told[0][0].startswith("ValueError: another evaluate") and told[0][2] is None
    for bad, error in (("1", TypeError), (-1, ValueError), (2, ValueError)):
        with pytest.raises(error, match="rank"):
            run(folder, out, rank=bad, world_size=2)
    # rank 0 removed its own shard and progress; rank 1's is rank 1's to remove (it was not in this group)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ddp.npz", "ddp.rank1-of-2.npz", "imgs", "one.npz"]


def test_ranks_from_the_environment(monkeypatch, tmp_path, capsys):
    for key in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(key, raising=False)
    assert ev._ranks_from_env() == (0, 1, 0)
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ValueError, match="WORLD_SIZE=2 is set but RANK is not"):
        ev._ranks_from_env()
    monkeypatch.setenv("RANK", "one")
    with pytest.raises(ValueError, match="RANK must be an integer, got 'one'"):
        ev._ranks_from_env()
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert ev._ranks_from_env() == (1, 2, 1)
    assert ev._rank_device("cuda", 1) == "cuda:1" and ev._rank_device("cuda:0", 1) == "cuda:0"
    assert ev._rank_device("cpu", 1) == "cpu"
    # WORLD_SIZE > 1 without a rendezvous address: one line, exit status 2
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    argv = ["evaluate", "--images", str(tmp_path), "--out", str(tmp_path / "r.npz"), "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot start the process group (WORLD_SIZE=2, gloo)") and err.count("\n") == 1


def test_torchrun_shards_resumes_per_rank_and_merges(folder, tmp_path, monkeypatch):
    """``torchrun --nproc_per_node 2 -m retinatorch evaluate``: two gloo ranks, each its own shard and lock, one
    resuming its interrupted shard, merged by rank 0 into the single-process output."""
    # the smallest shipped preset: the command runs as users run it (fresh processes know no test preset)
    kw = dict(preset="human-1deg", batch_size=1)
    ref = load(run(folder, tmp_path / "ref.npz", **kw)["out"])
    out = tmp_path / "ddp.npz"
    _partial_run(monkeypatch, folder, out, n=2, rank=1, world_size=2, **kw)  # rank 1: 2 of its 3 items saved
    assert len(list((tmp_path / "ddp.rank1-of-2.npz.parts").glob("batch-*.npz"))) == 2
    root = str(Path(ev.__file__).resolve().parents[1])  # this checkout's package, not an installed one
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RETINATORCH_DISK_CACHE": "0", "PYTHONPATH": root}
    for key in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    argv = ["--images", str(folder), "--out", str(out), "--preset", "human-1deg", "--batch-size", "1", "--no-progress"]
    r = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
        + ["-m", "retinatorch", "evaluate", *argv],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "rank 1 of 2: resuming from" in r.stdout and "2 of 3 images done in 2 saved batch(es); 1 to do" in r.stdout
    assert "rank 0 of 2: merged the 2 shards into" in r.stdout and "5 images (1 failed)" in r.stdout
    z = load(out)
    assert list(z) == list(ref)  # the single-process file's keys, in its order
    assert list(z["names"]) == list(ref["names"]) == [f"img{i}.png" for i in range(5)]
    assert list(z["failed"]) == ["broken.png"] and list(z["failed_reasons"]) == list(ref["failed_reasons"])
    assert int(z["rank"]) == 0 and int(z["world_size"]) == 1  # the whole output, as one process writes it
    for key in ("source_shape_px", "positions_deg", "cone_types", "wavelengths_nm", "integration_time_s"):
        np.testing.assert_array_equal(z[key], ref[key], err_msg=key)
    # other processes built their own front ends: float32 sums may round differently (as in the SIGKILL test)
    np.testing.assert_allclose(z["responses"], ref["responses"], rtol=1e-6, atol=0)
    # the shards, their progress folders and the locks are gone
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ddp.npz", "imgs", "ref.npz"]


def _responses(z, name):
    return z["responses"][list(z["names"]).index(name)]


def test_pixel_scale_follows_dtype_not_values(tmp_path):
    from PIL import Image

    dark = np.zeros((64, 64, 3), np.uint8)
    dark[::2] = 1  # a uint8 image whose values are only 0 and 1 is dark, not white
    Image.fromarray(dark).save(tmp_path / "dark.png")
    np.testing.assert_allclose(load_image(tmp_path / "dark.png", None, 64).numpy(), dark.transpose(2, 0, 1) / 255.0)
    np.save(tmp_path / "u8.npy", dark)
    np.testing.assert_allclose(load_image(tmp_path / "u8.npy", None, 64).numpy(), dark.transpose(2, 0, 1) / 255.0)
    u16 = np.full((64, 64, 3), 30000, np.uint16)
    np.save(tmp_path / "u16.npy", u16)
    np.testing.assert_allclose(load_image(tmp_path / "u16.npy", None, 64).numpy(), 30000 / 65535)
    b = np.zeros((64, 64, 3), bool)
    b[:, :32] = True
    np.save(tmp_path / "b.npy", b)
    np.testing.assert_array_equal(load_image(tmp_path / "b.npy", None, 64).numpy(), b.transpose(2, 0, 1) * 1.0)
    i16 = np.full((64, 64, 3), 100, np.int16)
    np.save(tmp_path / "i16.npy", i16)
    np.testing.assert_allclose(load_image(tmp_path / "i16.npy", None, 64).numpy(), 100 / 32767)
    f = np.full((64, 64, 3), 0.5)
    np.save(tmp_path / "f.npy", f)
    np.testing.assert_allclose(load_image(tmp_path / "f.npy", None, 64).numpy(), 0.5)


def test_png_modes_are_read_by_bit_depth(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(4)
    gray8 = rng.integers(0, 256, (24, 24), dtype=np.uint8)
    gray16 = rng.integers(0, 65536, (24, 24), dtype=np.uint16)
    rgb8 = rng.integers(0, 256, (24, 24, 3), dtype=np.uint8)
    alpha = rng.integers(0, 256, (24, 24), dtype=np.uint8)
    alpha[:, :12] = 0  # fully transparent half: its colours must still be read as stored
    bits = rng.random((24, 24)) > 0.5
    Image.fromarray(gray8).save(tmp_path / "L.png")
    Image.fromarray(gray16).save(tmp_path / "I16.png")
    Image.fromarray(rgb8).save(tmp_path / "RGB.png")
    Image.fromarray(np.dstack([gray8, alpha])).save(tmp_path / "LA.png")  # (H, W, 2) uint8: mode LA
    Image.fromarray(np.dstack([rgb8, alpha])).save(tmp_path / "RGBA.png")
    Image.fromarray(bits).save(tmp_path / "1.png")
    Image.fromarray(rgb8).quantize(colors=16).save(tmp_path / "P.png")
    with Image.open(tmp_path / "P.png") as p:  # the palette lookup, done here with numpy
        assert p.mode == "P"
        palette = np.array(p.getpalette(), dtype=np.float64).reshape(-1, 3)
        indices = np.asarray(p)
    expected = {
        "L.png": np.repeat(gray8[..., None] / 255.0, 3, -1),
        "I16.png": np.repeat(gray16[..., None] / 65535.0, 3, -1),  # 16 bits kept: not /255, not /max
        "RGB.png": rgb8 / 255.0,
        "LA.png": np.repeat(gray8[..., None] / 255.0, 3, -1),  # alpha dropped
        "RGBA.png": rgb8 / 255.0,  # alpha dropped, not composited on black
        "1.png": np.repeat(bits[..., None] * 1.0, 3, -1),
        "P.png": palette[indices] / 255.0,
    }
    for name, ref in expected.items():
        with Image.open(tmp_path / name) as im:
            assert im.mode == name.split(".")[0].replace("I16", "I;16"), (name, im.mode)
        got = load_image(tmp_path / name, None, 24).numpy().transpose(1, 2, 0)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-15, err_msg=name)  # exact divisions in float64


def _png16_rgb(a: np.ndarray) -> bytes:
    """A 16-bit RGB PNG encoded here (Pillow cannot write one): IHDR bit depth 16, colour type 2, filter 0."""
    h, w, _ = a.shape
    raw = b"".join(b"\x00" + a[i].astype(">u2").tobytes() for i in range(h))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def test_16bit_colour_png_is_read_at_8_bits_with_a_warning(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    (d / "deep.png").write_bytes(_png16_rgb(np.full((16, 16, 3), 30000, np.uint16)))
    np.testing.assert_allclose(load_image(d / "deep.png", None, 16).numpy(), (30000 >> 8) / 255)  # top byte /255
    logs = []
    assert run(d, tmp_path / "r.npz", log=logs.append)["processed"] == 1
    assert any("deep.png is a 16-bit colour image, which Pillow reads at 8 bits" in m for m in logs), logs


def test_float_outside_unit_range_is_reported_and_skipped(tmp_path):
    from PIL import Image

    d = tmp_path / "imgs"
    d.mkdir()
    good = np.full((16, 16, 3), 0.5)
    bad = good.copy()
    bad[3, 4, 1] = 1.0001  # must not be divided by 255
    np.save(d / "good.npy", good)
    np.save(d / "bad.npy", bad)
    Image.fromarray(np.full((16, 16), 1.5, np.float32)).save(d / "float.tif")  # a float TIFF, Pillow mode F
    logs = []
    s = run(d, tmp_path / "r.npz", log=logs.append)
    assert s["processed"] == 1 and s["failed"] == 2
    z = load(tmp_path / "r.npz")
    assert list(z["failed"]) == ["bad.npy", "float.tif"] and all("[0, 1]" in str(r) for r in z["failed_reasons"])
    assert any("bad.npy" in m and "[0, 1], got values in [0.5, 1.0001]" in m for m in logs), logs
    assert any("float.tif" in m and "[0, 1], got values in [1.5, 1.5]" in m for m in logs), logs


def test_16bit_png_keeps_its_range(tmp_path):
    from PIL import Image

    d = tmp_path / "imgs"
    d.mkdir()
    Image.fromarray(np.full((16, 16), 30000, np.uint16)).save(d / "gray16.png")
    assert Image.open(d / "gray16.png").mode in ("I;16", "I;16B", "I")
    np.save(d / "ref.npy", np.full((16, 16, 3), 30000 / 65535))
    Image.fromarray(np.full((16, 16, 3), 255, np.uint8)).save(d / "white.png")
    z = load(run(d, tmp_path / "r.npz")["out"])
    np.testing.assert_allclose(_responses(z, "gray16.png"), _responses(z, "ref.npy"), rtol=1e-6)
    assert not np.allclose(_responses(z, "gray16.png"), _responses(z, "white.png"), rtol=1e-2)


def test_pillow_mode_i_from_png_is_16_bit():
    from PIL import Image

    from retinatorch.evaluate import _pil_to_array

    im = Image.fromarray(np.full((8, 8), 30000, np.uint16)).convert("I")
    im.format = "PNG"  # Pillow opens some 16-bit PNGs as mode "I" (int32 holding 0..65535)
    a = _pil_to_array(im)
    assert a.dtype == np.uint16 and (a == 30000).all()
    for mode, dt in (("I;16", "<u2"), ("I;16B", ">u2")):
        a = _pil_to_array(Image.frombytes(mode, (8, 8), np.full((8, 8), 30000, dt).tobytes()))
        assert a.dtype == np.uint16 and (a == 30000).all(), mode


def _disk_moments(img: np.ndarray):
    """Total, and standard deviations along y and x, of an intensity image."""
    h, w = img.shape
    y, x = np.mgrid[:h, :w]
    total = img.sum()
    my, mx = (img * y).sum() / total, (img * x).sum() / total
    return total, np.sqrt((img * (y - my) ** 2).sum() / total), np.sqrt((img * (x - mx) ** 2).sum() / total)


def test_resize_keeps_the_aspect_ratio(tmp_path):
    from PIL import Image

    h, w, radius = 60, 120, 20.0
    y, x = np.mgrid[:h, :w]
    disk = ((y - (h - 1) / 2) ** 2 + (x - (w - 1) / 2) ** 2) <= radius**2  # centred in a 1:2 image
    Image.fromarray(disk).save(tmp_path / "disk.png")
    # a uniform disk of radius R has a standard deviation of R/2 along each axis
    crop = load_image(tmp_path / "disk.png", None, 32, "crop")[0].numpy()
    total, sy, sx = _disk_moments(crop)
    r = radius * 32 / 60  # the centred 60x60 square is resized to 32x32
    np.testing.assert_allclose([sy, sx], [r / 2, r / 2], rtol=0.02)  # pixelised edge, triangle filter's blur
    # each output pixel's weights sum to 1, so the total scales by the area factor, up to how the triangle
    # weights fall on the input grid at a factor of 60/32 (measured: 0.1%)
    np.testing.assert_allclose(total, disk.sum() * (32 / 60) ** 2, rtol=2e-3)
    stretch = load_image(tmp_path / "disk.png", None, 32, "stretch")[0].numpy()
    _, sy, sx = _disk_moments(stretch)
    np.testing.assert_allclose([sy, sx], [radius * 32 / 60 / 2, radius * 32 / 120 / 2], rtol=0.03)  # an ellipse
    pad = load_image(tmp_path / "disk.png", None, 32, "pad")[0].numpy()
    mean = disk.mean()
    # padded to 120x120 with the mean (rows 0..29 and 90..119), resized by 32/120: the top 7 rows are all pad
    np.testing.assert_allclose(pad[:7], mean, rtol=1e-12)
    np.testing.assert_allclose(pad[-7:], mean, rtol=1e-12)
    inside = pad[9:23]  # the image band (rows 8.0..24.0 of 32), background 0: the disk alone
    _, sy, sx = _disk_moments(inside)
    r = radius * 32 / 120
    np.testing.assert_allclose([sy, sx], [r / 2, r / 2], rtol=0.05)  # a 5 px disk: coarser pixelisation


def test_downscaling_is_antialiased(tmp_path):
    # 36 cycles over 256 px, downscaled 8x to 32 px (Nyquist: 16 cycles): aliased to 4 cycles over 32 px
    x = np.arange(256)
    grating = 0.5 + 0.5 * np.sin(2 * np.pi * 36 * (x + 0.5) / 256)
    np.save(tmp_path / "grating.npy", np.broadcast_to(grating[None, :, None], (256, 256, 3)).copy())
    f, s = 36 / 256, 8

    def amplitude(row):  # least-squares fit of the aliased 4-cycle sinusoid on the interior pixels
        i = np.arange(1, 31)
        m = np.stack([np.ones(30), np.cos(2 * np.pi * i / 8), np.sin(2 * np.pi * i / 8)], 1)
        c = np.linalg.lstsq(m, row[1:-1], rcond=None)[0]
        return np.hypot(c[1], c[2])

    got = amplitude(load_image(tmp_path / "grating.npy", None, 32)[0, 16].numpy())
    # reference: the triangle filter s px wide (weights 1 - |d|/s at the 2s input pixels d = ±0.5 .. ±7.5 from an
    # output pixel's centre) passes the grating with gain sum(w cos(2π f d)) / sum(w)
    d = np.arange(-s + 0.5, s)
    weights = 1 - np.abs(d) / s
    gain = abs((weights * np.cos(2 * np.pi * f * d)).sum() / weights.sum())
    np.testing.assert_allclose(got, 0.5 * gain, rtol=1e-9)  # the same filter, float64
    assert 0.5 * gain < 0.006
    # plain bilinear sampling (the earlier behaviour) interpolates 2 neighbours: gain cos(π f), 0.45 of 0.5
    plain = torch.nn.functional.interpolate(
        torch.as_tensor(np.broadcast_to(grating, (1, 1, 256, 256)).copy()), size=(32, 32), mode="bilinear"
    )[0, 0, 16].numpy()
    np.testing.assert_allclose(amplitude(plain), 0.5 * np.cos(np.pi * f), rtol=1e-9)


def test_small_images_are_upscaled_with_a_warning(tmp_path):
    from PIL import Image

    d = tmp_path / "imgs"
    d.mkdir()
    rng = np.random.default_rng(6)
    for name, shape in (("big.png", (40, 50)), ("small.png", (5, 7)), ("tiny.png", (4, 30))):
        Image.fromarray((rng.random((*shape, 3)) * 255).astype(np.uint8)).save(d / name)
    logs = []
    s = run(d, tmp_path / "r.npz", log=logs.append)
    assert s["processed"] == 3 and s["upscaled"] == 2  # crop: 5x5 and 4x4 regions to 16x16 px; 40x40 is shrunk
    warned = [m for m in logs if "is upscaled to 16x16 px" in m]
    assert len(warned) == 1 and "small.png (5x7 px)" in warned[0]  # the first one, by name
    assert any("2 of 3 images were upscaled (most: tiny.png, 4x30 px, x4)" in m for m in logs), logs
    z = load(tmp_path / "r.npz")
    assert z["source_shape_px"].tolist() == [[40, 50], [5, 7], [4, 30]]


def test_resize_image_pad_and_crop_shapes():
    t = torch.rand(3, 10, 30, dtype=torch.float64)
    np.testing.assert_array_equal(resize_image(t, 10, "crop").numpy(), t[:, :, 10:20].numpy())  # no resampling
    padded = resize_image(t, 30, "pad").numpy()
    np.testing.assert_array_equal(padded[:, 10:20], t.numpy())
    np.testing.assert_allclose(padded[:, :10], np.broadcast_to(t.numpy().mean((1, 2))[:, None, None], (3, 10, 30)))
    assert resize_image(t, (5, 15), "crop").shape == (3, 5, 15)
    with pytest.raises(ValueError, match="resize must be one of"):
        resize_image(t, 8, "fit")


def test_folder_npy_stacks_and_suffix_case(tmp_path):
    from PIL import Image

    d = tmp_path / "imgs"
    d.mkdir()
    rng = np.random.default_rng(2)
    np.save(d / "stack.npy", rng.random((2, 16, 16, 3)))
    np.save(d / "single.npy", rng.random((16, 16, 3)))
    np.save(tmp_path / "upper.npy", rng.random((16, 16, 3)))
    (tmp_path / "upper.npy").rename(d / "UPPER.NPY")
    Image.fromarray((rng.random((16, 16, 3)) * 255).astype(np.uint8)).save(d / "PIC.PNG")
    s = run(d, tmp_path / "r.npz")
    assert s["processed"] == 5 and s["failed"] == 0
    z = load(tmp_path / "r.npz")
    assert list(z["names"]) == ["PIC.PNG", "UPPER.NPY", "single.npy", "stack.npy[0]", "stack.npy[1]"]


def test_empty_or_unreadable_folder_is_an_error(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("not an image")
    with pytest.raises(ValueError, match=r"no images found in .*empty.*\.png"):
        run(empty, tmp_path / "e.npz")
    assert not (tmp_path / "e.npz").exists() and not (tmp_path / "e.npz.parts").exists()
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "a.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="no readable image"):
        run(broken, tmp_path / "b.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken", "empty"]  # no output, progress or lock
    for images in (empty, broken, tmp_path / "nope"):
        argv = ["evaluate", "--images", str(images), "--out", str(tmp_path / "c.npz"), "--preset", "tiny"]
        assert main([*argv, "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1, err  # one line, no traceback
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken", "empty"]


def test_cut_write_leaves_previous_file_intact(tmp_path, monkeypatch):
    from retinatorch.evaluate import _save_npz_atomic

    target = tmp_path / "r.npz"
    _save_npz_atomic(target, a=np.arange(3))
    real = np.savez

    def cut(f, **arrays):
        real(f, **arrays)
        f.truncate(10)  # half written when the process dies
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", cut)
    with pytest.raises(KeyboardInterrupt):
        _save_npz_atomic(target, a=np.arange(5))
    monkeypatch.undo()
    with np.load(target) as z:
        np.testing.assert_array_equal(z["a"], np.arange(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.npz"]


def _non_utf8_file(path: bytes, data: bytes) -> None:
    try:
        with open(path, "wb") as f:
            f.write(data)
    except OSError as e:  # e.g. macOS's APFS refuses names that are not UTF-8
        pytest.skip(f"this filesystem refuses a name that is not UTF-8 ({e})")


@pytest.fixture
def odd_folder(tmp_path, monkeypatch):
    """Two good images among files that cannot be processed, each of which stopped (or would hang) a run before."""
    from PIL import Image

    d = tmp_path / "odd"
    d.mkdir()
    rng = np.random.default_rng(3)
    for name in ("good0.png", "good1.png"):
        Image.fromarray((rng.random((20, 20, 3)) * 255).astype(np.uint8)).save(d / name)
    os.symlink("loop-b.png", d / "loop-a.png")  # a symbolic link loop: Path.resolve() raised RuntimeError
    os.symlink("loop-a.png", d / "loop-b.png")
    os.symlink("missing.png", d / "dangling.png")
    # a valid PNG whose name is not UTF-8: the names' hash raised UnicodeEncodeError before any image
    _non_utf8_file(os.fsencode(d) + b"/bad\xff\xfename.png", (d / "good0.png").read_bytes())
    (d / "empty.png").write_bytes(b"")
    (d / "empty.npy").write_bytes(b"")
    (d / "folder.png").mkdir()
    os.mkfifo(d / "fifo.png")  # reading it would wait forever for a writer
    os.mkfifo(d / "fifo.npy")
    locked = d / "locked.png"
    locked.write_bytes((d / "good1.png").read_bytes())
    locked.chmod(0)
    if os.access(locked, os.R_OK):  # root reads a 000 file: make the read fail as the kernel does for others
        real = ev.Path.read_bytes

        def read_bytes(self):
            if stat.S_IMODE(os.stat(self).st_mode) == 0:
                raise PermissionError(13, "Permission denied", str(self))
            return real(self)

        monkeypatch.setattr(ev.Path, "read_bytes", read_bytes)
    return d


ODD_REASONS = {
    "bad\\xff\\xfename.png": "its name is not valid UTF-8",
    "dangling.png": "is a dangling symbolic link (to missing.png, which does not exist)",
    "empty.npy": "is empty (0 bytes)",
    "empty.png": "is empty (0 bytes)",
    "fifo.npy": "is not a regular file",
    "fifo.png": "is not a regular file",
    "folder.png": "is a folder, not a file",
    "locked.png": "cannot be read (PermissionError: Permission denied)",
    "loop-a.png": "is a symbolic link loop",
    "loop-b.png": "is a symbolic link loop",
}


def test_odd_files_are_skipped_named_and_the_run_goes_on(odd_folder, tmp_path):
    for _ in range(2):  # and again on a rerun (the first run's output is recomputed)
        logs = []
        s = run(odd_folder, tmp_path / "r.npz", log=logs.append)
        assert s["processed"] == 2 and s["failed"] == len(ODD_REASONS)
        z = load(tmp_path / "r.npz")
        assert list(z["names"]) == ["good0.png", "good1.png"]
        # the non-UTF-8 name, escaped, sorts by its bytes as listed (b"bad\xff..." before b"dangling")
        assert sorted(z["failed"]) == sorted(ODD_REASONS)
        for name, reason in zip(z["failed"], z["failed_reasons"]):
            assert reason.startswith(ODD_REASONS[name]), (name, reason)
            assert any(m == f"skipped {name}: {reason}" for m in logs), (name, logs)
        for m in logs:
            m.encode("utf-8")  # every message prints on a UTF-8 stdout


def test_odd_files_cli_exit_status_and_output(odd_folder, tmp_path, capsys):
    argv = ["evaluate", "--images", str(odd_folder), "--out", str(tmp_path / "c.npz"), "--preset", "tiny"]
    assert main([*argv, "--no-progress", "--batch-size", "3"]) == 0
    out = capsys.readouterr().out
    out.encode("utf-8")
    assert "skipped bad\\xff\\xfename.png: its name is not valid UTF-8" in out
    assert "saved 2 images (10 failed)" in out


def test_images_argument_that_is_a_link_loop(tmp_path):
    os.symlink("b", tmp_path / "a")
    os.symlink("a", tmp_path / "b")
    with pytest.raises(ValueError, match="is a dangling symbolic link or a symbolic link loop"):
        run(tmp_path / "a", tmp_path / "r.npz")


def test_an_escaped_name_that_equals_a_real_name_is_made_unique(tmp_path):
    # a real file named with the four characters \xff, beside one whose name holds the byte 0xff
    (tmp_path / "bad\\xff.png").write_bytes(b"x")
    _non_utf8_file(os.fsencode(tmp_path) + b"/bad\xff.png", b"x")
    names = [name for name, _, _ in ev.list_items(tmp_path)]
    assert names == ["bad\\xff.png", "bad\\xff.png (name 2)"]
