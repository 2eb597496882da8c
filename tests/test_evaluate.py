import subprocess
import sys

import numpy as np
import pytest
import torch

from retinatorch.evaluate import evaluate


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
    summary = evaluate(folder, out, preset="human-1deg", batch_size=2, progress=False, log=logs.append)
    assert summary["processed"] == 5 and summary["failed"] == 1 and summary["images_per_s"] > 0
    assert any("broken.png" in m for m in logs)  # a clear message names the file
    with np.load(out) as z:
        assert z["responses"].shape == (5, z["positions_deg"].shape[0])
        assert list(z["names"]) == [f"img{i}.png" for i in range(5)] and list(z["failed"]) == ["broken.png"]
        assert np.isfinite(z["responses"]).all() and (z["responses"] > 0).all()
    assert not (tmp_path / "res.partial.npz").exists()


def _interrupt_after_first_batch(monkeypatch):
    import retinatorch.evaluate as ev

    real, calls = ev._run_batch, []

    def step(*args, **kwargs):
        calls.append(1)
        if len(calls) > 1:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(ev, "_run_batch", step)


def _clean(folder, out):
    evaluate(folder, out, preset="human-1deg", batch_size=2, progress=False, log=lambda m: None)
    with np.load(out) as z:
        return {k: z[k] for k in ("names", "responses", "failed")}


def test_resume_after_interruption(folder, tmp_path, monkeypatch):
    full = _clean(folder, tmp_path / "res.npz")
    _interrupt_after_first_batch(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        evaluate(folder, tmp_path / "again.npz", preset="human-1deg", batch_size=2, progress=False, log=print)
    monkeypatch.undo()
    assert (tmp_path / "again.partial.npz").exists() and not (tmp_path / "again.npz").exists()
    # the first batch (broken.png, img0.png) is in the partial file: the rerun does only the rest
    summary = evaluate(
        folder, tmp_path / "again.npz", preset="human-1deg", batch_size=2, progress=False, log=lambda m: None
    )
    assert summary["new"] == 4 and summary["processed"] == 5
    with np.load(tmp_path / "again.npz") as z:
        np.testing.assert_allclose(z["responses"], full["responses"], rtol=1e-6)
        assert list(z["names"]) == list(full["names"])
    assert not (tmp_path / "again.partial.npz").exists()


def test_truncated_partial_file_is_ignored(folder, tmp_path, monkeypatch):
    full = _clean(folder, tmp_path / "ref.npz")
    out = tmp_path / "res.npz"
    _interrupt_after_first_batch(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        evaluate(folder, out, preset="human-1deg", batch_size=2, progress=False, log=lambda m: None)
    monkeypatch.undo()
    partial = tmp_path / "res.partial.npz"
    data = partial.read_bytes()
    partial.write_bytes(data[: len(data) // 2])  # cut mid-write
    logs = []
    s = evaluate(folder, out, preset="human-1deg", batch_size=2, progress=False, log=logs.append)
    assert s["new"] == 5 and s["processed"] == 5
    assert any("ignoring unreadable progress file" in m and "starting over" in m for m in logs), logs
    assert (tmp_path / "res.partial.npz.corrupt").read_bytes() == data[: len(data) // 2]  # moved aside, not deleted
    with np.load(out) as z:
        np.testing.assert_allclose(z["responses"], full["responses"], rtol=1e-6)


def test_partial_file_from_other_folder_is_not_reused(folder, tmp_path, monkeypatch):
    from PIL import Image

    other = tmp_path / "other"
    other.mkdir()
    rng = np.random.default_rng(7)
    for p in folder.iterdir():  # same names, other content
        if p.name != "broken.png":
            Image.fromarray((rng.random((40, 50, 3)) * 255).astype(np.uint8)).save(other / p.name)
    (other / "broken.png").write_bytes(b"not a png at all")
    ref = _clean(other, tmp_path / "ref.npz")
    out = tmp_path / "res.npz"
    _interrupt_after_first_batch(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        evaluate(folder, out, preset="human-1deg", batch_size=2, progress=False, log=lambda m: None)
    monkeypatch.undo()
    logs = []
    s = evaluate(other, out, preset="human-1deg", batch_size=2, progress=False, log=logs.append)
    assert s["new"] == 5
    assert any("ignoring progress file" in m and "starting over" in m for m in logs), logs
    with np.load(out) as z:
        np.testing.assert_array_equal(z["names"], ref["names"])
        np.testing.assert_allclose(z["responses"], ref["responses"], rtol=1e-6)


def test_cli_interrupt_saves_progress_and_resumes(folder, tmp_path, monkeypatch, capsys):
    from retinatorch.evaluate import main

    full = _clean(folder, tmp_path / "ref.npz")
    out = tmp_path / "res.npz"
    argv = ["evaluate", "--images", str(folder), "--out", str(out), "--preset", "human-1deg", "--batch-size", "2"]
    argv.append("--no-progress")
    _interrupt_after_first_batch(monkeypatch)
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"interrupted: 2 of 6 images done, progress saved to {tmp_path / 'res.partial.npz'}" in err
    assert "run the same command to resume" in err
    monkeypatch.undo()
    assert main(argv) == 0
    with np.load(out) as z:
        np.testing.assert_allclose(z["responses"], full["responses"], rtol=1e-6)
        assert list(z["failed"]) == ["broken.png"]


def test_cli_checks_out_folder_and_device_up_front(folder, tmp_path, capsys):
    from retinatorch.evaluate import main

    out = tmp_path / "missing" / "res.npz"
    assert main(["evaluate", "--images", str(folder), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "does not exist" in err and str(tmp_path / "missing") in err
    if not torch.cuda.is_available():
        argv = ["evaluate", "--images", str(folder), "--out", str(tmp_path / "r.npz"), "--device", "cuda"]
        assert main(argv + ["--no-progress"]) == 2
        err = capsys.readouterr().err
        assert "error:" in err and "CUDA is not available" in err
    assert not (tmp_path / "r.npz").exists()


def test_cli_help_lists_presets_with_sizes(capsys):
    from retinatorch.evaluate import PRESETS, main

    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for name, cfg in PRESETS.items():
        size = cfg["image_size"]
        assert f"{name}: {size}x{size} px, {cfg['field_of_view_deg']:g} deg" in text
    for opt in ("--images", "--out", "--preset", "--batch-size", "--device", "--workers", "--no-progress"):
        assert opt in text
    assert "(default: 8)" in text and "(default: cpu)" in text and "(default: 0)" in text
    assert "(default: human-2deg)" in text


def test_npy_stack_and_bad_arguments(tmp_path):
    stack = np.random.default_rng(1).random((3, 64, 64, 3))
    np.save(tmp_path / "stack.npy", stack)
    s = evaluate(tmp_path / "stack.npy", tmp_path / "s.npz", preset="human-1deg", progress=False, log=lambda m: None)
    assert s["processed"] == 3
    with pytest.raises(ValueError, match="preset must be one of"):
        evaluate(tmp_path / "stack.npy", tmp_path / "x.npz", preset="owl")
    with pytest.raises(ValueError, match="folder of images or a .npy stack"):
        evaluate(tmp_path / "missing", tmp_path / "x.npz", preset="human-1deg")


def test_cli(folder, tmp_path):
    out = tmp_path / "cli.npz"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "retinatorch",
            "evaluate",
            "--images",
            str(folder),
            "--out",
            str(out),
            "--preset",
            "human-1deg",
            "--batch-size",
            "4",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "5 images" in r.stdout and "broken.png" in r.stdout and out.exists()
    bad = subprocess.run(
        [sys.executable, "-m", "retinatorch", "evaluate", "--images", str(tmp_path / "nope"), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "error:" in bad.stderr


def _worker(rank, folder, out, init):
    torch.distributed.init_process_group("gloo", init_method=f"file://{init}", rank=rank, world_size=2)
    evaluate(folder, out, preset="human-1deg", batch_size=2, progress=False, log=lambda m: None)
    torch.distributed.barrier()
    torch.distributed.destroy_process_group()


def test_two_gloo_processes_shard(folder, tmp_path):
    # torch.distributed on CPU: each of two gloo ranks takes every other image and writes its own shard
    out = tmp_path / "ddp.npz"
    torch.multiprocessing.spawn(_worker, args=(folder, out, tmp_path / "init"), nprocs=2, join=True)
    names = []
    for r in range(2):
        with np.load(tmp_path / f"ddp.rank{r}.npz") as z:
            names += list(z["names"]) + list(z["failed"])
            assert int(z["world_size"]) == 2 and int(z["rank"]) == r
    assert sorted(names) == sorted([f"img{i}.png" for i in range(5)] + ["broken.png"])


def _responses(z, name):
    return z["responses"][list(z["names"]).index(name)]


def test_pixel_scale_follows_dtype_not_values(tmp_path):
    from PIL import Image

    from retinatorch.evaluate import load_image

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


def test_float_outside_unit_range_is_reported_and_skipped(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    good = np.full((64, 64, 3), 0.5)
    bad = good.copy()
    bad[3, 4, 1] = 1.0001  # must not be divided by 255
    np.save(d / "good.npy", good)
    np.save(d / "bad.npy", bad)
    logs = []
    s = evaluate(d, tmp_path / "r.npz", preset="human-1deg", progress=False, log=logs.append)
    assert s["processed"] == 1 and s["failed"] == 1
    with np.load(tmp_path / "r.npz") as z:
        assert list(z["failed"]) == ["bad.npy"] and "[0, 1]" in str(z["failed_reasons"][0])
    assert any("bad.npy" in m and "[0, 1]" in m for m in logs)


def test_16bit_png_keeps_its_range(tmp_path):
    from PIL import Image

    d = tmp_path / "imgs"
    d.mkdir()
    Image.fromarray(np.full((64, 64), 30000, np.uint16)).save(d / "gray16.png")
    assert Image.open(d / "gray16.png").mode in ("I;16", "I;16B", "I")
    np.save(d / "ref.npy", np.full((64, 64, 3), 30000 / 65535))
    Image.fromarray(np.full((64, 64, 3), 255, np.uint8)).save(d / "white.png")
    evaluate(d, tmp_path / "r.npz", preset="human-1deg", progress=False, log=lambda m: None)
    with np.load(tmp_path / "r.npz") as z:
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


def test_folder_npy_stacks_and_suffix_case(tmp_path):
    from PIL import Image

    d = tmp_path / "imgs"
    d.mkdir()
    rng = np.random.default_rng(2)
    np.save(d / "stack.npy", rng.random((2, 64, 64, 3)))
    np.save(d / "single.npy", rng.random((64, 64, 3)))
    np.save(tmp_path / "upper.npy", rng.random((64, 64, 3)))
    (tmp_path / "upper.npy").rename(d / "UPPER.NPY")
    Image.fromarray((rng.random((64, 64, 3)) * 255).astype(np.uint8)).save(d / "PIC.PNG")
    s = evaluate(d, tmp_path / "r.npz", preset="human-1deg", progress=False, log=lambda m: None)
    assert s["processed"] == 5 and s["failed"] == 0
    with np.load(tmp_path / "r.npz") as z:
        assert sorted(z["names"]) == sorted(["stack.npy[0]", "stack.npy[1]", "single.npy", "UPPER.NPY", "PIC.PNG"])


def test_empty_or_unreadable_folder_is_an_error(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("not an image")
    with pytest.raises(ValueError, match=r"no images found in .*empty.*\.png"):
        evaluate(empty, tmp_path / "e.npz", preset="human-1deg", progress=False, log=lambda m: None)
    assert not (tmp_path / "e.npz").exists() and not (tmp_path / "e.partial.npz").exists()
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "a.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="no readable image"):
        evaluate(broken, tmp_path / "b.npz", preset="human-1deg", progress=False, log=lambda m: None)
    assert not (tmp_path / "b.npz").exists() and not (tmp_path / "b.partial.npz").exists()
    r = subprocess.run(
        [sys.executable, "-m", "retinatorch", "evaluate", "--images", str(empty), "--out", str(tmp_path / "c.npz")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 2 and "no images found" in r.stderr and not (tmp_path / "c.npz").exists()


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
