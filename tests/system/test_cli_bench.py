"""``tpq bench rollouts`` through the real CLI: JSON shape, the written file, options, bad values."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main
from app.commands.bench import BENCHMARKS, batch_layout
from app.domains import domain_names, get_domain


def test_json_covers_every_domain_and_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "res"
    code = main(
        ["bench", "rollouts", "--json", "--batch", "12", "--repeats", "1", "--out", str(out)]
    )
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    assert list(printed) == list(domain_names())  # the plugins' too (examples/tpq-line-world)
    for name, row in printed.items():
        assert set(row) == {"state_steps_per_s", "batch", "K"}
        assert isinstance(row["state_steps_per_s"], float) and row["state_steps_per_s"] > 0
        assert row["batch"] == 20  # batch_layout(12) = (10, 2, 1): at least the 12 asked for
        assert row["K"] == get_domain(name).K
    assert json.loads((out / "rollouts.json").read_text()) == printed


def test_domain_selection_and_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(
            [
                "bench",
                "rollouts",
                "--domains",
                "mountain_car",
                "--batch",
                "100",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "mountain_car" in text and "cart_pole" not in text
    saved = json.loads((tmp_path / "rollouts.json").read_text())
    assert list(saved) == ["mountain_car"] and saved["mountain_car"]["batch"] == 100


def test_batch_layout_reaches_the_requested_batch() -> None:
    assert batch_layout(10_000) == (10, 100, 10)
    assert batch_layout(12) == (10, 2, 1)
    for batch in (1, 7, 12, 99, 100, 1001, 12345):
        P, Q, N = batch_layout(batch)
        assert P * Q * N >= batch and P * Q * N < batch + P * N
    with pytest.raises(ValueError, match="batch must be >= 1, got 0"):
        batch_layout(0)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--batch", "0"], "--batch: must be >= 1, got 0"),
        (["--batch", "many"], "--batch: must be an integer, got 'many'"),
        (["--domains", "pendulum"], "unknown domain 'pendulum'"),
        (["--clock", "sundial"], "invalid choice: 'sundial'"),
        (["--budget", "0"], "budget must be > 0 seconds, got 0.0"),
    ],
)
def test_bad_values_exit_2_naming_them(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["bench", "rollouts", *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_every_benchmark_is_a_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--help"])
    assert exc.value.code == 0
    help_text = capsys.readouterr().out
    assert all(name in help_text for name in BENCHMARKS)


@pytest.mark.parametrize("given, expected", [(None, "1"), ("3", "3")])
def test_the_cli_limits_blas_threads_unless_told_otherwise(given, expected) -> None:
    """A fresh interpreter that loads the CLI before numpy gets one BLAS thread (parallelism is
    by processes), and keeps a value the caller set."""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if given is not None:
        env["OPENBLAS_NUM_THREADS"] = given
    code = "import app.cli, os; import numpy; print(os.environ['OPENBLAS_NUM_THREADS'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[2])
    assert out.stdout.strip() == expected
