"""Secrets from protected files and systemd credentials; redaction in logs and status."""

from __future__ import annotations

import io
import json
import os

import pytest
import structlog

from gyrogate.secrets import (
    REDACTED,
    RedactSecrets,
    Secret,
    SecretError,
    read_secret,
    redact_mapping,
)


def _file(tmp_path, text: str, mode: int):
    path = tmp_path / "secret"
    path.write_text(text)
    path.chmod(mode)
    return path


@pytest.mark.parametrize("mode", [0o600, 0o400])
def test_owner_only_file_is_read_without_its_newline(tmp_path, mode):
    path = _file(tmp_path, "s3cret-pw\n", mode)
    secret = read_secret(f"file:{path}")
    assert secret.reveal() == "s3cret-pw"
    assert "s3cret" not in repr(secret) and "s3cret" not in str(secret)
    assert f"{secret}" == repr(secret)


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660, 0o644, 0o620])
def test_group_or_world_accessible_file_is_refused(tmp_path, mode):
    path = _file(tmp_path, "s3cret-pw", mode)
    with pytest.raises(SecretError) as err:
        read_secret(f"file:{path}")
    message = str(err.value)
    assert f"{mode:04o}" in message and "chmod 600" in message
    assert "s3cret" not in message


def test_credential_from_the_credentials_directory(tmp_path):
    (tmp_path / "mqtt-password").write_text("from-systemd")
    env = {"CREDENTIALS_DIRECTORY": str(tmp_path)}
    assert read_secret("credential:mqtt-password", environ=env).reveal() == "from-systemd"


def test_credential_errors_say_what_to_add_to_the_unit(tmp_path):
    with pytest.raises(SecretError, match="LoadCredential=http-token:"):
        read_secret("credential:http-token", environ={})
    with pytest.raises(SecretError, match="no credential 'http-token'"):
        read_secret("credential:http-token", environ={"CREDENTIALS_DIRECTORY": str(tmp_path)})
    with pytest.raises(SecretError, match="no '/'"):
        read_secret("credential:../etc/shadow", environ={"CREDENTIALS_DIRECTORY": "/"})


@pytest.mark.parametrize(
    ("spec", "reason"),
    [
        ("hunter2", "expected 'file:/path'"),
        ("file:relative/path", "absolute"),
        ("file:/nonexistent/gyrogate-secret", "does not exist"),
        ("env:PASSWORD", "unknown kind"),
    ],
)
def test_bad_specs_are_explained_without_echoing_a_value(spec, reason):
    with pytest.raises(SecretError, match=reason) as err:
        read_secret(spec)
    assert "hunter2" not in str(err.value)


def test_empty_spec_is_no_secret():
    assert not read_secret("")
    assert read_secret("  ").reveal() == ""


def test_status_mapping_is_redacted_nested():
    status = {
        "uplink": {"mqtt": {"host": "broker", "password": "pw", "username": "car"}},
        "http_token": "abc",
        "items": [{"token": "t"}, Secret("x")],
        "empty_password": "",
    }
    out = redact_mapping(status)
    assert out["uplink"]["mqtt"] == {"host": "broker", "password": REDACTED, "username": "car"}
    assert out["http_token"] == REDACTED
    assert out["items"] == [{"token": REDACTED}, REDACTED]
    assert out["empty_password"] == ""  # nothing to hide: shows that none is set
    assert status["uplink"]["mqtt"]["password"] == "pw"  # the original is untouched


def test_log_processor_masks_keys_values_and_registered_text(tmp_path):
    processor = RedactSecrets()
    path = _file(tmp_path, "tok-123456", 0o600)
    secret = read_secret(f"file:{path}")
    processor.register(secret)
    out = io.StringIO()
    logger = structlog.wrap_logger(
        structlog.PrintLogger(file=out),
        processors=[processor, structlog.processors.JSONRenderer()],
    )
    logger.info(
        "uplink.http_failed",
        url="https://fleet/ingest?token=tok-123456",
        mqtt_password="pw",
        token=secret,
        settings={"password": "pw2", "host": "h"},
    )
    line = out.getvalue()
    assert "tok-123456" not in line and '"pw"' not in line and "pw2" not in line
    event = json.loads(line)
    assert event["url"] == f"https://fleet/ingest?token={REDACTED}"
    assert event["mqtt_password"] == REDACTED and event["token"] == REDACTED
    assert event["settings"] == {"password": REDACTED, "host": "h"}


def test_the_configured_logging_redacts_secrets_read(tmp_path, capsys):
    from gyrogate.log import configure_logging, get_logger

    path = _file(tmp_path, "very-secret-value", 0o600)
    secret = read_secret(f"file:{path}")
    configure_logging("info", json_lines=True)
    try:
        raise ConnectionError(f"login refused for {secret.reveal()}")
    except ConnectionError:
        get_logger("test").exception("uplink.login_failed")
    err = capsys.readouterr().err
    assert "login_failed" in err and "very-secret-value" not in err


def test_permissions_are_checked_on_the_file_not_a_symlink_target_mode(tmp_path):
    target = _file(tmp_path, "pw", 0o644)
    link = tmp_path / "link"
    os.symlink(target, link)
    with pytest.raises(SecretError, match="0644"):
        read_secret(f"file:{link}")
