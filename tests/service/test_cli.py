"""`mrm-serve` argument handling: flags override the environment; bad settings exit 2 with one line."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from service.cli import build_parser, main, settings_from
from tests.service.conftest import SERVE


def test_flags_override_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MRM_PORT", "9001")
    monkeypatch.setenv("MRM_QUEUE_SIZE", "5")
    monkeypatch.setenv("MRM_OPENVINO_OPTIONS", '{"precision": "ACCURACY"}')
    settings = settings_from(
        build_parser().parse_args(["--port", "9002", "--model", "/x/m.onnx", "--threads", "3"])
    )
    assert settings.port == 9002  # flag wins
    assert settings.queue_size == 5  # environment kept where no flag is given
    assert settings.model_path == Path("/x/m.onnx") and settings.threads == 3
    assert settings.openvino_options == {"precision": "ACCURACY"}
    assert settings.max_upload_bytes == 20 * 1024 * 1024 and settings.max_pixels == 12_000_000


def test_defaults_without_environment_or_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("MRM_PORT", "MRM_HOST", "MRM_MODEL_PATH", "MRM_PROVIDER"):
        monkeypatch.delenv(name, raising=False)
    settings = settings_from(build_parser().parse_args([]))
    assert (settings.host, settings.port, settings.provider) == ("127.0.0.1", 8000, "auto")
    assert settings.precision == "auto"
    assert settings.model_path == Path("/models/monoresmatch.onnx")


@pytest.mark.parametrize(
    ("argv", "env", "needle"),
    [
        (["--port", "70000"], {}, "port"),
        (["--queue-size", "-1"], {}, "queue_size"),
        ([], {"MRM_TIMEOUT_S": "soon"}, "timeout_s"),
        (["--provider", "gpu"], {}, "invalid choice"),
        (["--precision", "fp8"], {}, "invalid choice"),
        ([], {"MRM_PRECISION": "int4"}, "precision"),
        (["--max-pixels", "many"], {}, "invalid int value"),
    ],
)
def test_bad_settings_exit_2_with_one_line(
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    argv: list[str],
    env: dict[str, str],
    needle: str,
) -> None:
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(SystemExit) as exited:
        main(argv)
    assert exited.value.code == 2
    stderr = capsys.readouterr().err
    assert stderr.startswith("mrm-serve: error:") and len(stderr.strip().splitlines()) == 1
    assert needle in stderr


def test_help_lists_every_flag() -> None:
    done = subprocess.run([str(SERVE), "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0
    flags = ("--model", "--host", "--port", "--threads", "--provider", "--max-upload-bytes", "--max-pixels")
    for flag in (*flags, "--queue-size", "--max-concurrency", "--timeout-s", "--shutdown-timeout-s"):
        assert flag in done.stdout
