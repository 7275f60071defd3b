"""ogm-serve settings (defaults < OGM_* environment < flags) and content negotiation."""

from __future__ import annotations

import os

import pytest

from ogm_service import codec
from ogm_service.cli import settings_from
from ogm_service.settings import ModelSource, ServiceSettings, SettingsError


def test_defaults_bind_loopback_without_token():
    s = settings_from([], {})
    assert s.host == "127.0.0.1" and s.token is None and s.models == ()
    assert ServiceSettings.from_dict(s.to_dict()) == s


def test_environment_then_flags(tmp_path):
    env = {"OGM_PORT": "9100", "OGM_MAX_STREAMS": "5", "OGM_STREAM_TTL_S": "2.5",
           "OGM_MODEL_DIR": os.pathsep.join(["a=/m/one", "/m/two"]), "OGM_TOKEN": "t0k",
           "OGM_UNRELATED": "x"}
    s = settings_from([], env)
    assert (s.port, s.max_streams, s.stream_ttl_s, s.token) == (9100, 5, 2.5, "t0k")
    assert s.models == (ModelSource("a", "/m/one"), ModelSource("two", "/m/two"))
    (tmp_path / "tok").write_text("from-file\n")
    s = settings_from(["--port", "9200", "--model-dir", "b=/m/three", "--token-file",
                       str(tmp_path / "tok")], env)
    assert (s.port, s.max_streams, s.token) == (9200, 5, "from-file")
    assert s.models == (ModelSource("b", "/m/three"),)
    assert s.redacted()["token"] == "***"
    s = settings_from(["--backend", "openvino", "--precision", "bf16"], {"OGM_PRECISION": "fp32"})
    assert (s.backend, s.precision) == ("openvino", "bf16")
    assert settings_from([], {"OGM_BACKEND": "auto", "OGM_PRECISION": "auto"}).precision == "auto"


@pytest.mark.parametrize("env,flags,message", [
    ({"OGM_PORT": "eighty"}, [], "setting port"),
    ({}, ["--workers", "0"], "workers must be positive"),
    ({}, ["--stream-ttl-s", "0"], "stream_ttl_s must be positive"),
    ({"OGM_TOKEN": "  "}, [], "token is empty"),
    ({}, ["--model-dir", "a=/x", "--model-dir", "a=/y"], "model names must be unique"),
    ({}, ["--model-dir", "a="], "NAME=DIR or DIR"),
    ({}, ["--token-file", "/nonexistent/token"], "--token-file"),
])
def test_bad_settings_name_the_setting(env, flags, message):
    with pytest.raises(SettingsError, match=message):
        settings_from(flags, env)


def test_accept_negotiation():
    assert codec.negotiate(None) == codec.JSON
    assert codec.negotiate("*/*") == codec.JSON
    assert codec.negotiate("application/octet-stream") == codec.BINARY
    assert codec.negotiate(f"{codec.JSON};q=0.5, {codec.ROS_JSON}") == codec.ROS_JSON
    assert codec.negotiate(f"text/html, {codec.BINARY};q=0.1") == codec.BINARY
    assert codec.negotiate("text/html, image/png") is None
    assert codec.negotiate(f"{codec.BINARY};q=0") is None
