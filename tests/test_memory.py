"""The memory guard's bounds (issue #27 §3): the process's own limits (RLIMIT_AS, the cgroup's memory.max or
memory.limit_in_bytes) beside 80% of MemAvailable and the user's limit.

The cgroup and /proc files are written under a fake root (``tmp_path``); the expected bounds are worked out by hand
from the numbers written there, so each test states its reference in its arithmetic. The RLIMIT_AS case runs a real
``ulimit -v`` in a subprocess.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import retinatorch as rt
from retinatorch import memory

GiB = 2**30
MiB = 2**20
REPO = Path(__file__).resolve().parents[1]


def _write(root: Path, files: dict) -> Path:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return root


def _mountinfo(*lines: str) -> str:
    return "22 1 0:20 / /proc rw,nosuid - proc proc rw\n" + "".join(line + "\n" for line in lines)


V2_MOUNT = "30 22 0:26 / /sys/fs/cgroup rw,nosuid,nodev,noexec,relatime - cgroup2 cgroup2 rw,nsdelegate"
V1_MOUNT = "36 32 0:33 / /sys/fs/cgroup/memory rw,nosuid,nodev,noexec,relatime - cgroup cgroup rw,memory"


class TestCgroupV2:
    def test_slurm_job_limit_above_the_step(self, tmp_path):
        # Slurm's layout: the job's cgroup holds memory.max, the step below it says "max" (no limit of its own).
        # The job's headroom is 4 GiB - (1.5 GiB current - 0.5 GiB inactive file cache) = 3 GiB
        job = "sys/fs/cgroup/system.slice/slurmstepd.scope/job_7"
        root = _write(
            tmp_path,
            {
                "proc/self/cgroup": "0::/system.slice/slurmstepd.scope/job_7/step_0/user/task_0\n",
                "proc/self/mountinfo": _mountinfo(V2_MOUNT),
                f"{job}/memory.max": f"{4 * GiB}\n",
                f"{job}/memory.current": f"{3 * GiB // 2}\n",
                f"{job}/memory.stat": f"anon 1000\nfile {GiB}\ninactive_file {GiB // 2}\nactive_file 7\n",
                f"{job}/step_0/memory.max": "max\n",
                f"{job}/step_0/memory.current": f"{GiB}\n",
                f"{job}/step_0/user/task_0/memory.max": "max\n",
            },
        )
        (bound,) = memory._cgroup_bounds(root)
        assert bound.bytes == 3 * GiB
        assert "memory.max" in bound.source and "/sys/fs/cgroup/system.slice/slurmstepd.scope/job_7)" in bound.source
        assert "--mem" in bound.change

    def test_the_tightest_level_wins(self, tmp_path):
        # parent: 8 GiB - 1 GiB = 7 GiB; child: 2 GiB - 1.5 GiB = 0.5 GiB (no memory.stat: nothing reclaimable)
        root = _write(
            tmp_path,
            {
                "proc/self/cgroup": "0::/a/b\n",
                "proc/self/mountinfo": _mountinfo(V2_MOUNT),
                "sys/fs/cgroup/a/memory.max": f"{8 * GiB}\n",
                "sys/fs/cgroup/a/memory.current": f"{GiB}\n",
                "sys/fs/cgroup/a/b/memory.max": f"{2 * GiB}\n",
                "sys/fs/cgroup/a/b/memory.current": f"{3 * GiB // 2}\n",
            },
        )
        (bound,) = memory._cgroup_bounds(root)
        assert bound.bytes == GiB // 2 and "/sys/fs/cgroup/a/b)" in bound.source

    def test_container_with_its_own_namespace(self, tmp_path):
        # Docker/Kubernetes with a cgroup namespace: "0::/" and the container's cgroup mounted at /sys/fs/cgroup
        root = _write(
            tmp_path,
            {
                "proc/self/cgroup": "0::/\n",
                "proc/self/mountinfo": _mountinfo(V2_MOUNT),
                "sys/fs/cgroup/memory.max": f"{GiB}\n",
                "sys/fs/cgroup/memory.current": f"{256 * MiB}\n",
            },
        )
        (bound,) = memory._cgroup_bounds(root)
        assert bound.bytes == GiB - 256 * MiB

    def test_max_everywhere_is_no_bound(self, tmp_path):
        root = _write(
            tmp_path,
            {
                "proc/self/cgroup": "0::/user.slice\n",
                "proc/self/mountinfo": _mountinfo(V2_MOUNT),
                "sys/fs/cgroup/user.slice/memory.max": "max\n",
                "sys/fs/cgroup/user.slice/memory.current": f"{GiB}\n",
            },
        )
        assert memory._cgroup_bounds(root) == []

    def test_over_the_limit_is_zero_headroom(self, tmp_path):
        root = _write(
            tmp_path,
            {
                "proc/self/cgroup": "0::/\n",
                "proc/self/mountinfo": _mountinfo(V2_MOUNT),
                "sys/fs/cgroup/memory.max": f"{GiB}\n",
                "sys/fs/cgroup/memory.current": f"{2 * GiB}\n",
            },
        )
        assert memory._cgroup_bounds(root)[0].bytes == 0

    def test_mount_point_with_escapes_and_no_mountinfo(self, tmp_path):
        # mountinfo writes a space as \040; without mountinfo the usual /sys/fs/cgroup is read
        mount = r"30 22 0:26 / /my\040cgroup rw - cgroup2 cgroup2 rw"
        root = _write(
            tmp_path / "a",
            {
                "proc/self/cgroup": "0::/j\n",
                "proc/self/mountinfo": _mountinfo(mount),
                "my cgroup/j/memory.max": f"{GiB}\n",
                "my cgroup/j/memory.current": "0\n",
            },
        )
        assert memory._cgroup_bounds(root)[0].bytes == GiB
        root = _write(
            tmp_path / "b",
            {
                "proc/self/cgroup": "0::/j\n",
                "sys/fs/cgroup/j/memory.max": f"{GiB}\n",
                "sys/fs/cgroup/j/memory.current": f"{GiB // 4}\n",
            },
        )
        assert memory._cgroup_bounds(root)[0].bytes == 3 * GiB // 4

    def test_nothing_readable_is_no_bound(self, tmp_path):
        assert memory._cgroup_bounds(tmp_path) == []
        _write(tmp_path, {"proc/self/cgroup": "0::/x\n", "proc/self/mountinfo": _mountinfo(V2_MOUNT)})
        assert memory._cgroup_bounds(tmp_path) == []  # the cgroup's files are missing


class TestCgroupV1:
    # a hybrid host: memory on cgroup v1, the unified (v2) hierarchy mounted beside it without the memory controller
    CGROUP = "12:pids:/docker/abc\n4:memory:/docker/abc\n1:name=systemd:/docker/abc\n0::/docker/abc\n"
    MOUNTS = _mountinfo(
        "32 22 0:29 / /sys/fs/cgroup ro - tmpfs tmpfs ro,mode=755",
        V1_MOUNT,
        "40 32 0:37 / /sys/fs/cgroup/pids rw - cgroup cgroup rw,pids",
        "42 32 0:39 / /sys/fs/cgroup/unified rw - cgroup2 cgroup2 rw",
    )

    def test_limit_minus_usage(self, tmp_path):
        # 2 GiB - (768 MiB usage - 256 MiB total_inactive_file) = 1.5 GiB; the local inactive_file (1 MiB) is not
        # the hierarchical one and is not used
        d = "sys/fs/cgroup/memory/docker/abc"
        root = _write(
            tmp_path,
            {
                "proc/self/cgroup": self.CGROUP,
                "proc/self/mountinfo": self.MOUNTS,
                f"{d}/memory.limit_in_bytes": f"{2 * GiB}\n",
                f"{d}/memory.usage_in_bytes": f"{768 * MiB}\n",
                f"{d}/memory.stat": f"inactive_file {MiB}\ntotal_inactive_file {256 * MiB}\n",
                "sys/fs/cgroup/memory/docker/memory.limit_in_bytes": "9223372036854771712\n",
                "sys/fs/cgroup/memory/memory.limit_in_bytes": "9223372036854771712\n",
                "sys/fs/cgroup/unified/docker/abc/cgroup.procs": "1\n",  # no memory.max: v2 has no memory here
            },
        )
        (bound,) = memory._cgroup_bounds(root)
        assert bound.bytes == 3 * GiB // 2
        assert "memory.limit_in_bytes" in bound.source and "/sys/fs/cgroup/memory/docker/abc)" in bound.source

    def test_the_kernels_no_limit_is_no_bound(self, tmp_path):
        # v1 writes "no limit" as 2^63 rounded down to a page: 9223372036854771712
        d = "sys/fs/cgroup/memory/docker/abc"
        root = _write(
            tmp_path,
            {
                "proc/self/cgroup": self.CGROUP,
                "proc/self/mountinfo": self.MOUNTS,
                f"{d}/memory.limit_in_bytes": "9223372036854771712\n",
                f"{d}/memory.usage_in_bytes": f"{GiB}\n",
                "sys/fs/cgroup/memory/memory.limit_in_bytes": "9223372036854771712\n",
            },
        )
        assert memory._cgroup_bounds(root) == []

    def test_container_without_its_own_namespace(self, tmp_path):
        # an old Docker: /proc/self/cgroup names the host's path, the container's cgroup is mounted as the root
        root = _write(
            tmp_path,
            {
                "proc/self/cgroup": "4:memory:/docker/abc\n",
                "proc/self/mountinfo": _mountinfo(
                    "36 32 0:33 /docker/abc /sys/fs/cgroup/memory ro - cgroup cgroup rw,memory"
                ),
                "sys/fs/cgroup/memory/memory.limit_in_bytes": f"{GiB}\n",
                "sys/fs/cgroup/memory/memory.usage_in_bytes": f"{GiB // 2}\n",
            },
        )
        assert memory._cgroup_bounds(root)[0].bytes == GiB // 2


class TestProcBounds:
    def test_available_memory_from_meminfo(self, tmp_path):
        _write(tmp_path, {"proc/meminfo": "MemTotal: 16000000 kB\nMemFree: 1000 kB\nMemAvailable: 8000000 kB\n"})
        assert memory._available_bytes(root=tmp_path) == 8000000 * 1024
        assert memory._available_bytes(root=tmp_path / "none") is None  # a fake root reads nothing else

    def test_address_space_headroom(self, tmp_path):
        # RLIMIT_AS 3 GiB soft, 4 GiB hard, VmSize 1 GiB: 2 GiB left; RLIMIT_DATA 2 GiB, VmData 512 MiB: 1.5 GiB
        _write(tmp_path, {"proc/self/status": f"Name: python\nVmSize: {GiB // 1024} kB\nVmData: {512 * 1024} kB\n"})
        (as_,) = memory._rlimit_bounds(tmp_path, {"RLIMIT_AS": (3 * GiB, 4 * GiB), "RLIMIT_DATA": (-1, -1)})
        assert as_.bytes == 2 * GiB and as_.source.startswith("RLIMIT_AS (ulimit -v)") and "ulimit -v" in as_.change
        assert "hard limit, 4.29 GB" in as_.change
        bounds = memory._rlimit_bounds(tmp_path, {"RLIMIT_AS": (-1, -1), "RLIMIT_DATA": (2 * GiB, -1)})
        assert [b.bytes for b in bounds] == [3 * GiB // 2] and "RLIMIT_DATA (ulimit -d)" in bounds[0].source
        assert memory._rlimit_bounds(tmp_path, {"RLIMIT_AS": (-1, -1), "RLIMIT_DATA": (-1, -1)}) == []

    def test_real_process_reads(self):
        # this process's own files: whatever they say, they parse into non-negative bounds
        for b in memory._rlimit_bounds() + memory._cgroup_bounds():
            assert b.bytes >= 0 and b.source and b.change


class TestLeastBound:
    @pytest.fixture
    def fake_root(self, tmp_path, monkeypatch):
        # 10 GiB available (80%: 8 GiB), a cgroup with 1 GiB of headroom, no rlimits
        _write(
            tmp_path,
            {
                "proc/meminfo": f"MemAvailable: {10 * GiB // 1024} kB\n",
                "proc/self/cgroup": "0::/\n",
                "proc/self/mountinfo": _mountinfo(V2_MOUNT),
                "sys/fs/cgroup/memory.max": f"{2 * GiB}\n",
                "sys/fs/cgroup/memory.current": f"{GiB}\n",
            },
        )
        monkeypatch.setattr(memory, "_ROOT", str(tmp_path))
        monkeypatch.setattr(memory, "_getrlimits", lambda: {})
        return tmp_path

    def test_the_cgroup_binds_and_is_named(self, fake_root):
        assert rt.memory_limit_bytes() == GiB
        memory.check_memory(GiB, "a request", "make it smaller")  # at the limit: allowed
        with pytest.raises(
            rt.MemoryLimitError, match=r"more than the memory limit of 1.07 GB \(the cgroup's memory.max"
        ):
            memory.check_memory(GiB + 1, "a request", "make it smaller")

    def test_the_user_limit_only_lowers(self, fake_root):
        with rt.memory_limit(GiB // 2):
            assert rt.memory_limit_bytes() == GiB // 2
            with pytest.raises(rt.MemoryLimitError, match="set by set_memory_limit_bytes.*raise the limit"):
                memory.check_memory(GiB, "a request", "make it smaller")
        with rt.memory_limit(100 * GiB):
            assert rt.memory_limit_bytes() == GiB  # above the cgroup's: the cgroup still binds
        with rt.memory_limit(None):  # the guard off, at the caller's risk
            assert rt.memory_limit_bytes() is None
            memory.check_memory(100 * GiB, "a request", "make it smaller")

    def test_available_memory_binds(self, fake_root):
        (fake_root / "sys/fs/cgroup/memory.max").write_text("max\n")
        assert rt.memory_limit_bytes() == int(0.8 * 10 * GiB)
        with pytest.raises(rt.MemoryLimitError, match=r"80% of the 10.7 GB available \(MemAvailable"):
            memory.check_memory(9 * GiB, "a request", "make it smaller")

    def test_cuda_is_bound_by_its_free_memory_only(self, fake_root, monkeypatch):
        # host limits (cgroup, rlimits) do not bound device memory: 80% of the device's 3 GiB free, else the user's
        monkeypatch.setattr(memory.torch.cuda, "is_available", lambda: True)
        monkeypatch.setattr(memory.torch.cuda, "mem_get_info", lambda device: (3 * GiB, 80 * GiB))
        assert rt.memory_limit_bytes("cuda") == int(0.8 * 3 * GiB)
        with pytest.raises(rt.MemoryLimitError, match="80% of the 3.22 GB free on the CUDA device"):
            memory.check_memory(3 * GiB, "a request", "make it smaller", device="cuda")
        with rt.memory_limit(GiB // 4):
            assert rt.memory_limit_bytes("cuda") == GiB // 4
        assert rt.memory_limit_bytes() == GiB  # the CPU: still the cgroup's

    def test_the_cgroup_read_again_on_each_check(self, fake_root):
        (fake_root / "sys/fs/cgroup/memory.current").write_text(f"{GiB + GiB // 2}\n")
        assert rt.memory_limit_bytes() == GiB // 2


@pytest.mark.skipif(shutil.which("bash") is None or not Path("/proc/self/status").exists(), reason="needs Linux bash")
def test_ulimit_v_gives_a_memory_limit_error_not_a_raw_memory_error():
    # issue #27 §3's case: under `ulimit -v`, ConeMosaic.generate(60x60 deg at (20, 0)) needs ~12 GB (its estimate).
    # The guard allowed it (80% of MemAvailable) and numpy then failed with a raw MemoryError. The address-space
    # limit is this process's VmSize + 1 GiB (a child importing retinatorch holds no more than this pytest process),
    # so the child has at most ~1 GiB of headroom: the request must be refused naming RLIMIT_AS, while a small
    # mosaic still builds
    status = memory._proc_fields(Path("/proc/self/status"))
    limit = status["VmSize"] + GiB
    others = [b.bytes for b in memory._cgroup_bounds()] + [0.8 * (memory._available_bytes() or 0)]
    if min(others) <= limit:
        pytest.skip("this machine's own memory bounds are tighter than the test's ulimit -v")
    code = (
        "import retinatorch as rt\n"
        "try:\n"
        "    rt.ConeMosaic.generate(size_deg=(60, 60), center_deg=(20, 0))\n"
        "    print('ALLOWED')\n"
        "except rt.MemoryLimitError as e:\n"
        "    print('REFUSED', e)\n"
        "print('SMALL', rt.ConeMosaic.generate(size_deg=0.2, seed=0).n_cones > 0)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "RETINATORCH_MEMORY_LIMIT_BYTES"}
    env.update(RETINATORCH_DISK_CACHE="0", PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    out = subprocess.run(
        ["bash", "-c", f'ulimit -v {limit // 1024} && exec "$0" -c "$1"', sys.executable, code],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=120,
    )
    assert out.returncode == 0, out.stdout + out.stderr  # not killed, no raw MemoryError traceback
    assert "REFUSED" in out.stdout and "RLIMIT_AS (ulimit -v)" in out.stdout, out.stdout + out.stderr
    assert "lattice of 6.5" in out.stdout and "raise RLIMIT_AS with `ulimit -v`" in out.stdout
    assert "SMALL True" in out.stdout, out.stdout + out.stderr
