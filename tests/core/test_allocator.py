"""ogm_infer.allocator: the malloc settings glibc takes, and an arena cap below one refused."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from ogm_infer.allocator import cap_malloc_arenas
from ogm_infer.errors import ConfigError


@pytest.mark.parametrize("arenas", [0, -2])
def test_an_arena_cap_below_one_is_refused(arenas):
    with pytest.raises(ConfigError, match="at least 1"):
        cap_malloc_arenas(arenas)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt only")
def test_glibc_takes_both_settings():
    # A process of its own: the settings are process-wide.
    code = ("from ogm_infer.allocator import cap_malloc_arenas, keep_freed_memory; "
            "print(keep_freed_memory(), cap_malloc_arenas(2))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True"]
