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


def test_resume_after_interruption(folder, tmp_path):
    out = tmp_path / "res.npz"
    evaluate(folder, out, preset="human-1deg", batch_size=2, progress=False, log=lambda m: None)
    with np.load(out) as z:
        full = {k: z[k] for k in ("names", "responses")}
    # an interrupted run leaves the first two results in the partial file: the rerun does only the rest
    np.savez(
        tmp_path / "again.partial.npz",
        names=full["names"][:2],
        responses=full["responses"][:2],
        failed=np.array([], dtype=str),
        failed_reasons=np.array([], dtype=str),
        preset=np.array("human-1deg"),
    )
    summary = evaluate(
        folder, tmp_path / "again.npz", preset="human-1deg", batch_size=2, progress=False, log=lambda m: None
    )
    assert summary["new"] == 3 and summary["processed"] == 5
    with np.load(tmp_path / "again.npz") as z:
        np.testing.assert_allclose(z["responses"], full["responses"], rtol=1e-6)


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
