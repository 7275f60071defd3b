"""ogm-serve settings (defaults < OGM_* environment < flags) and content negotiation."""

from __future__ import annotations

import os

import pytest

from ogm_service import codec
from ogm_service.auth import Authenticator, Principal
from ogm_service.cli import settings_from
from ogm_service.settings import ModelSource, ServiceSettings, SettingsError


def test_defaults_bind_loopback_without_token():
    s = settings_from([], {})
    assert s.host == "127.0.0.1" and s.principals == () and s.models == ()
    assert ServiceSettings.from_dict(s.to_dict()) == s


def test_environment_then_flags(tmp_path):
    env = {"OGM_PORT": "9100", "OGM_MAX_STREAMS": "5", "OGM_STREAM_TTL_S": "2.5",
           "OGM_MODEL_DIR": os.pathsep.join(["a=/m/one", "/m/two"]), "OGM_TOKEN": "t0k",
           "OGM_UNRELATED": "x"}
    s = settings_from([], env)
    assert (s.port, s.max_streams, s.stream_ttl_s) == (9100, 5, 2.5)
    assert s.principals == (Principal("default", "t0k"),)
    assert s.models == (ModelSource("a", "/m/one"), ModelSource("two", "/m/two"))
    (tmp_path / "tok").write_text("from-file\n")
    s = settings_from(["--port", "9200", "--model-dir", "b=/m/three", "--token-file",
                       str(tmp_path / "tok")], env)
    assert (s.port, s.max_streams) == (9200, 5)
    assert s.principals == (Principal("default", "from-file"),)
    assert s.models == (ModelSource("b", "/m/three"),)
    assert s.redacted()["principals"] == ["default"] and "from-file" not in str(s.redacted())
    assert ServiceSettings.from_dict(s.to_dict()) == s
    s = settings_from(["--backend", "openvino", "--precision", "bf16"], {"OGM_PRECISION": "fp32"})
    assert (s.backend, s.precision) == ("openvino", "bf16")
    assert settings_from([], {"OGM_BACKEND": "auto", "OGM_PRECISION": "auto"}).precision == "auto"
    # "auto" unless named: OpenVINO bf16 where the CPU has bf16, onnxruntime fp32 elsewhere.
    assert (settings_from([], {}).backend, settings_from([], {}).precision) == ("auto", None)
    assert settings_from([], {"OGM_BACKEND": "onnxruntime"}).backend == "onnxruntime"


def test_connection_and_origin_settings():
    s = settings_from([], {"OGM_HEADER_TIMEOUT_S": "2.5",
                           "OGM_ALLOWED_ORIGINS": "https://a.example, http://b.example:8080"})
    assert s.header_timeout_s == 2.5
    assert s.allowed_origins == ("https://a.example", "http://b.example:8080")
    assert ServiceSettings.from_dict(s.to_dict()) == s
    s = settings_from(["--allowed-origin", "https://c.example", "--max-connections", "64"],
                      {"OGM_ALLOWED_ORIGINS": "https://a.example"})
    assert s.allowed_origins == ("https://c.example",) and s.max_connections == 64
    assert settings_from([], {}).allowed_origins == ()


def test_allocator_settings_from_flags_and_environment():
    s = settings_from([], {})
    assert (s.keep_freed_memory, s.malloc_arenas) == (True, 2)
    s = settings_from([], {"OGM_KEEP_FREED_MEMORY": "false", "OGM_MALLOC_ARENAS": "0"})
    assert (s.keep_freed_memory, s.malloc_arenas) == (False, 0)
    assert ServiceSettings.from_dict(s.to_dict()) == s
    s = settings_from(["--keep-freed-memory", "--malloc-arenas", "4"],
                      {"OGM_KEEP_FREED_MEMORY": "0", "OGM_MALLOC_ARENAS": "1"})
    assert (s.keep_freed_memory, s.malloc_arenas) == (True, 4)
    assert settings_from(["--no-keep-freed-memory"], {}).keep_freed_memory is False
    assert settings_from([], {"OGM_KEEP_FREED_MEMORY": "yes"}).keep_freed_memory is True


def test_token_file_of_named_principals(tmp_path):
    f = tmp_path / "tokens"
    f.write_text("# fleet\ncar-a:tok-a-123\r\n\ncar-b:tok:b:456\n")
    s = settings_from(["--token-file", str(f)], {})
    assert s.principals == (Principal("car-a", "tok-a-123"), Principal("car-b", "tok:b:456"))
    assert s.principals[0].__repr__() == "Principal('car-a')"  # no token in logs
    auth = Authenticator(s.principals)
    assert auth.principal(b"Bearer tok-a-123") == "car-a"
    assert auth.principal(b"bearer tok:b:456") == "car-b"
    for wrong in (b"Bearer tok-a-12", b"Bearer tok-a-1234", b"Basic tok-a-123", b"tok-a-123", None):
        assert auth.principal(wrong) is None, wrong
    assert Authenticator(()).principal(None) == "anonymous"
    assert settings_from([], {"OGM_TOKEN_FILE": str(f)}).principals == s.principals


@pytest.mark.parametrize("env,flags,message", [
    ({"OGM_PORT": "eighty"}, [], "setting port"),
    ({}, ["--workers", "0"], "workers must be positive"),
    ({}, ["--stream-ttl-s", "0"], "stream_ttl_s must be positive"),
    ({"OGM_TOKEN": ""}, [], "OGM_TOKEN: the token is empty"),
    ({"OGM_TOKEN": "s3cret "}, [], "OGM_TOKEN: the token has leading or trailing whitespace"),
    ({"OGM_TOKEN": "s3 cret"}, [], "whitespace or control characters"),
    ({}, ["--model-dir", "a=/x", "--model-dir", "a=/y"], "model names must be unique"),
    ({}, ["--model-dir", "a="], "NAME=DIR or DIR"),
    ({}, ["--token-file", "/nonexistent/token"], "token file /nonexistent/token"),
    ({}, ["--max-wait-s", "0"], "max_wait_s must be positive"),
    ({}, ["--header-timeout-s", "0"], "header_timeout_s must be positive"),
    ({}, ["--allowed-origin", "https://dash.example/app"], "must be scheme://host"),
    ({"OGM_ALLOWED_ORIGINS": "*"}, [], "allowed origin '\\*'"),
    ({}, ["--malloc-arenas", "-1"], "malloc_arenas must be 0 \\(glibc's default\\) or more"),
    ({"OGM_MALLOC_ARENAS": "two"}, [], "setting malloc_arenas"),
    ({"OGM_KEEP_FREED_MEMORY": "maybe"}, [], "setting keep_freed_memory"),
])
def test_bad_settings_name_the_setting(env, flags, message):
    with pytest.raises(SettingsError, match=message):
        settings_from(flags, env)


@pytest.mark.parametrize("text,message", [
    ("", "no token in the file"),
    ("car-a:tok-a \n", "line 1 \\(principal 'car-a'\\): the token has leading or trailing"),
    ("car-a: tok-a\n", "leading or trailing whitespace"),
    (" s3cret\n", "line 1: the token has leading or trailing whitespace"),
    ("car-a:tok-a\nbad name:tok-b\n", "line 2: principal name 'bad name'"),
    ("car-a:tok-a\ncar-a:tok-b\n", "principal names must be unique"),
    ("car-a:same\ncar-b:same\n", "two principals share a token"),
    ("car-a:tok-a\nno-colon\n", "line 2: expected name:token"),
])
def test_bad_token_files_are_refused_at_startup(tmp_path, text, message):
    f = tmp_path / "tokens"
    f.write_text(text)
    with pytest.raises(SettingsError, match=message):
        settings_from(["--token-file", str(f)], {})


def test_accept_negotiation():
    assert codec.negotiate(None) == codec.JSON
    assert codec.negotiate("*/*") == codec.JSON
    assert codec.negotiate("application/octet-stream") == codec.BINARY
    assert codec.negotiate(f"{codec.JSON};q=0.5, {codec.ROS_JSON}") == codec.ROS_JSON
    assert codec.negotiate(f"text/html, {codec.BINARY};q=0.1") == codec.BINARY
    assert codec.negotiate("text/html, image/png") is None
    assert codec.negotiate(f"{codec.BINARY};q=0") is None


def test_service_offers_every_shipped_model_by_default_and_one_by_name():
    from ogm_service.catalog import ModelCatalog

    assert ModelCatalog(settings_from([], {})).names() == ["default", "realtime"]
    catalog = ModelCatalog(settings_from(["--model", "realtime"], {}))
    assert catalog.names() == ["realtime"] and catalog.default_name == "realtime"
    catalog.load()
    assert catalog.get("realtime").prototype.model.metadata.grid_spec.shape == (128, 128)
