"""coocc.runtime: the command's malloc tunables and thread budget."""

import os
import platform
import subprocess
import sys

import pytest

from coocc.runtime import MALLOC_TUNABLES, intra_op_threads, tuned_environment

glibc = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")


@glibc
def test_tunables_are_added_once_and_a_users_choice_is_kept():
    env = tuned_environment({"PATH": "/bin"})
    assert env == {"PATH": "/bin", "GLIBC_TUNABLES": MALLOC_TUNABLES}
    assert tuned_environment(env) is None  # already tuned: no second exec
    other = tuned_environment({"GLIBC_TUNABLES": "glibc.rtld.nns=2"})
    assert other == {"GLIBC_TUNABLES": f"glibc.rtld.nns=2:{MALLOC_TUNABLES}"}
    assert tuned_environment({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}) is None
    assert tuned_environment({"COOCC_MALLOC": "system"}) is None


@glibc
def test_the_process_reexecutes_itself_with_the_tunables_and_its_arguments():
    script = (
        "import os, sys\n"
        "from coocc.runtime import reexec_with_tuned_malloc\n"
        "reexec_with_tuned_malloc()\n"
        "print(os.environ['GLIBC_TUNABLES'], *sys.argv[1:])\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "COOCC_MALLOC")}
    out = subprocess.run(
        [sys.executable, "-c", script, "a", "b c"], capture_output=True, text=True, env=env
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [MALLOC_TUNABLES, "a", "b", "c"]


def test_workers_leave_the_step_the_remaining_cores(monkeypatch):
    monkeypatch.setattr("coocc.runtime.available_cores", lambda: 2)
    assert [intra_op_threads(w) for w in (0, 1, 2, 5)] == [2, 1, 1, 1]


def test_auto_workers_feed_a_gpu_and_leave_a_cpu_step_its_cores(monkeypatch) -> None:
    from coocc import runtime
    from coocc.config import load_config

    monkeypatch.setattr(runtime, "available_cores", lambda: 16)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    assert runtime.loader_workers("auto", "cpu") == 0
    assert runtime.loader_workers("auto", "cuda") == 8  # 15 cores beside it, at most 8
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    assert runtime.loader_workers("auto", "cuda") == 3  # a quarter of the node, one kept
    assert runtime.loader_workers(2, "cuda") == 2 and runtime.loader_workers(0, "cpu") == 0
    assert load_config("nusc-r101-896x1600").data.workers == "auto"
    assert load_config("openocc-mconet").data.workers == "auto"
    assert load_config("tiny-synth").data.workers == 0  # the CPU models keep none
    with pytest.raises(Exception, match=r"data\.workers"):
        load_config("tiny-synth", ["data.workers=many"])
