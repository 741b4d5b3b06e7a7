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
