"""ogm-serve applies its malloc settings (ogm_infer.allocator) at start and logs what it applied;
the settings reach it through ogm-bench serve's --server-arg as well."""

from __future__ import annotations

import re

import pytest

from ogm_bench import serve as bench_serve
from serving import Server, free_port
from tiny_export import tiny_export

APPLIED = re.compile(r"INFO ogm_service: allocator: (.*)$", re.MULTILINE)


def applied(log_text: str) -> list[str]:
    return APPLIED.findall(log_text)


@pytest.mark.parametrize("flags,says", [
    (["--malloc-arenas", "2"],
     "freed memory kept (mmap and trim thresholds raised); malloc arenas capped at 2"),
    (["--no-keep-freed-memory", "--malloc-arenas", "0"],
     "freed memory: glibc's thresholds; malloc arenas: glibc's default"),
], ids=["arenas-2", "glibc-defaults"])
def test_the_server_logs_the_allocator_settings_it_applied(tmp_path_factory, flags, says):
    export = tiny_export(tmp_path_factory)
    log = tmp_path_factory.mktemp("allocator") / "server.log"
    s = Server(log, ["--model-dir", f"tiny={export}", "--log-level", "info", *flags])
    try:
        with s.client() as c:
            assert c.get("/v2/health/ready").status_code == 200
    finally:
        s.stop()
    assert applied(log.read_text()) == [says], log.read_text()[-2000:]


def test_bench_serve_passes_the_allocator_flags_to_its_server(tmp_path_factory):
    export = tiny_export(tmp_path_factory)
    log = tmp_path_factory.mktemp("bench") / "server.log"
    args = bench_serve.build_parser().parse_args([
        "--model-dir", str(export), "--streams", "1", "--server-arg=--no-keep-freed-memory",
        "--server-arg=--malloc-arenas=3", "--server-arg=--log-level=info"])
    proc = bench_serve.start_server(args, free_port(), log)
    try:
        assert proc.poll() is None
    finally:
        proc.terminate()
        proc.wait(10)
    assert applied(log.read_text()) == [
        "freed memory: glibc's thresholds; malloc arenas capped at 3"], log.read_text()[-2000:]
