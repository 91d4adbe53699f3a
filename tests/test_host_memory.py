"""The training commands' huge-page allocator (urbannav_jax/host_memory.py)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from urbannav_jax import host_memory

PROBE = ("import os; from urbannav_jax import host_memory; host_memory.reexec_with_huge_pages(); "
         "print(repr(os.environ.get('GLIBC_TUNABLES')))")


def test_the_tunable_is_added_once_beside_the_users_own():
    assert host_memory.environment_with_huge_pages({}) == {"GLIBC_TUNABLES": host_memory.TUNABLE}
    env = host_memory.environment_with_huge_pages({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2", "HOME": "/h"})
    assert env == {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2:" + host_memory.TUNABLE, "HOME": "/h"}
    assert host_memory.environment_with_huge_pages(env) is None  # already there: no second exec
    assert host_memory.environment_with_huge_pages({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}) is None
    assert host_memory.environment_with_huge_pages({host_memory.OPT_OUT: "1"}) is None
    assert host_memory.environment_with_huge_pages({host_memory.OPT_OUT: "0"}) is not None


def _probe(**env: str) -> str:
    base = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", host_memory.OPT_OUT)}
    return subprocess.run([sys.executable, "-c", PROBE], env={**base, **env}, capture_output=True, text=True,
                          check=True, timeout=60).stdout.strip()


@pytest.mark.skipif(not host_memory.huge_pages_supported(), reason="needs Linux, glibc >= 2.35 and THP not off")
def test_a_process_reexecutes_itself_under_the_tunable_and_keeps_its_command_line():
    assert _probe() == repr(host_memory.TUNABLE)
    assert _probe(**{host_memory.OPT_OUT: "1"}) == "None"


def test_an_unsupported_platform_is_left_alone(monkeypatch):
    monkeypatch.setattr(host_memory.sys, "platform", "darwin")
    assert not host_memory.huge_pages_supported()
    monkeypatch.setattr(host_memory.os, "execve", lambda *a: pytest.fail("must not re-execute"))
    host_memory.reexec_with_huge_pages()  # returns: nothing to do there
