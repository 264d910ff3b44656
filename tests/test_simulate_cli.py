"""``dmcd simulate``: figures, CSV, plot, --set, --config; in-process and once as a subprocess."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import subprocess
import sys
from fractions import Fraction
from pathlib import Path
from typing import Any

import pytest

from dmcd import cli
from dmcd.runtime.simulate import simulate
from dmcd.schema import Config

REPO = Path(__file__).resolve().parent.parent
SIM_YAML = REPO / "config" / "sim.yaml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SHORT = ("--move", "0.0501", "--from", "0.05")  # a 0.1 mm move: 0.79 s + 1 s at rest
HEADER = ["t", "x_ref", "v_ref", "a_ref", "x", "v", "u", "tau_a", "tau_b"]
FLOAT_KEYS = (
    "duration", "final_error", "max_following_error", "overshoot", "rms_error_standstill",
    "energy", "peak_torque",
)  # fmt: skip


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """Run ``dmcd simulate ARGV`` in-process; return (status, stdout, stderr)."""
    status = cli.main(["simulate", *argv])
    out, err = capsys.readouterr()
    return status, out, err


def figures(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, Any]:
    """Run ``dmcd simulate --json ARGV``: exactly one JSON object on stdout."""
    status, out, err = run(capsys, "--json", *argv)
    assert status == 0, err
    assert len(out.strip().splitlines()) == 1
    doc = json.loads(out)
    assert isinstance(doc, dict)
    return doc


def read_csv(path: Path) -> tuple[list[str], list[list[float]]]:
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], [[float(x) for x in row] for row in rows[1:]]


def expected_cycles(duration: str, period: str = "0.001") -> int:
    """floor(duration/period) + 1 in exact decimal arithmetic (what the user typed)."""
    return math.floor(Fraction(duration) / Fraction(period)) + 1


# -- --json --------------------------------------------------------------------------------


def test_json_figures_and_their_types(capsys: pytest.CaptureFixture[str]) -> None:
    doc = figures(capsys, *SHORT)
    for key in FLOAT_KEYS:
        assert type(doc[key]) is float, key
        assert math.isfinite(doc[key]), key
    assert doc["settle_time"] is None or type(doc["settle_time"]) is float
    assert type(doc["cycles"]) is int
    # the same figures as the library's run of the same move
    want = simulate(Config(), 0.0501, 0.05).metrics
    assert doc == want
    assert doc["cycles"] == math.floor((doc["duration"] + 1.0) / 1e-3 + 1e-9) + 1
    assert doc["overshoot"] >= 0.0 and doc["energy"] > 0.0 and doc["peak_torque"] <= 0.5


@pytest.mark.parametrize("duration", ["0.3", "0.0255", "1", "0.001"])
def test_cycles_for_an_explicit_duration(capsys: pytest.CaptureFixture[str], duration: str) -> None:
    doc = figures(capsys, *SHORT, "--duration", duration)
    assert doc["cycles"] == expected_cycles(duration)


def test_from_defaults_to_0_05(capsys: pytest.CaptureFixture[str]) -> None:
    a = figures(capsys, "--move", "0.0501", "--duration", "0.3")
    b = figures(capsys, *SHORT, "--duration", "0.3")
    assert a == b


# -- --csv and --plot ------------------------------------------------------------------------


def test_csv_one_row_per_cycle(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "run.csv"
    doc = figures(capsys, *SHORT, "--duration", "0.3", "--csv", str(path))
    header, rows = read_csv(path)
    assert header[: len(HEADER)] == HEADER
    assert len(rows) == doc["cycles"] == 301
    assert all(len(row) == len(header) for row in rows)
    assert [row[0] for row in rows] == [k * 1e-3 for k in range(301)]
    assert rows[0][header.index("x_ref")] == 0.05
    tau_a, tau_b, u = (header.index(c) for c in ("tau_a", "tau_b", "u"))
    for row in rows:
        assert math.isclose(row[tau_a] + row[tau_b], row[u], rel_tol=1e-12, abs_tol=1e-15)


def test_csv_human_output_names_the_file(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    path = tmp_path / "run.csv"
    status, out, err = run(capsys, *SHORT, "--duration", "0.05", "--csv", str(path))
    assert status == 0, err
    assert str(path) in out
    assert len(read_csv(path)[1]) == 51


def test_plot_writes_a_png(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    path = tmp_path / "run.png"
    status, out, err = run(capsys, *SHORT, "--duration", "0.2", "--plot", str(path))
    assert status == 0, err
    assert str(path) in out
    assert path.read_bytes()[:8] == PNG_MAGIC


@pytest.mark.parametrize("name", ["run.txt", "run", "run.png.csv"])
def test_plot_bad_suffix_exits_2_before_any_work(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, name: str
) -> None:
    csv_path = tmp_path / "run.csv"
    status, out, err = run(capsys, *SHORT, "--csv", str(csv_path), "--plot", str(tmp_path / name))
    assert status == 2
    assert out == ""
    assert "--plot" in err
    assert list(tmp_path.iterdir()) == []


def test_unwritable_csv_exits_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    status, out, err = run(capsys, *SHORT, "--csv", str(tmp_path / "no" / "run.csv"))
    assert (status, out) == (2, "")
    assert "--csv" in err
    status, _, err = run(capsys, *SHORT, "--csv", str(tmp_path))
    assert status == 2 and "--csv" in err


# -- --set -----------------------------------------------------------------------------------


def test_set_eps_bw_zero_removes_the_preload(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    on, off = tmp_path / "on.csv", tmp_path / "off.csv"
    with_split = figures(capsys, *SHORT, "--duration", "0.3", "--csv", str(on))
    without = figures(
        capsys, *SHORT, "--duration", "0.3", "--csv", str(off), "--set", "split.eps_bw=0"
    )
    header, rows_on = read_csv(on)
    _, rows_off = read_csv(off)
    p, a, b = (header.index(c) for c in ("preload", "tau_a", "tau_b"))
    assert all(row[p] == 0.0 for row in rows_off)
    assert all(row[a] == row[b] for row in rows_off)  # motors in step throughout
    assert max(row[p] for row in rows_on) > 0.04  # 0.1 mm from the target: mostly preloaded
    assert with_split != without
    assert without["energy"] < with_split["energy"]


def test_set_unknown_path_suggests_the_key(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, err = run(capsys, *SHORT, "--set", "split.eps_bq=1")
    assert (status, out) == (2, "")
    assert "split.eps_bq" in err
    assert "eps_bw" in err.split("split.eps_bq", 1)[1]  # a suggestion after the bad key
    status, _, err = run(capsys, *SHORT, "--set", "splitt.eps_bw=1")
    assert status == 2 and "splitt" in err


def test_set_bad_value_names_the_path(capsys: pytest.CaptureFixture[str]) -> None:
    for value in ("-1", "abc", "nan"):
        status, out, err = run(capsys, *SHORT, "--set", f"split.eps_bw={value}")
        assert (status, out) == (2, ""), value
        assert "split.eps_bw" in err, value


@pytest.mark.parametrize("item", ["split.eps_bw", "=1", ""])
def test_set_without_equals_exits_2(capsys: pytest.CaptureFixture[str], item: str) -> None:
    status, out, err = run(capsys, *SHORT, "--set", item)
    assert (status, out) == (2, "")
    assert "dotted.path=value" in err


def test_set_last_override_wins(capsys: pytest.CaptureFixture[str]) -> None:
    a = figures(capsys, *SHORT, "--duration", "0.3", "--set", "split.eps_bw=0")
    b = figures(
        capsys, *SHORT, "--duration", "0.3", "--set", "split.eps_bw=0.02", "--set", "split.eps_bw=0"
    )
    assert a == b


# -- --config --------------------------------------------------------------------------------


def test_repo_config_is_the_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    assert SIM_YAML.is_file()
    assert figures(capsys, *SHORT, "--config", str(SIM_YAML)) == figures(capsys, *SHORT)


def test_config_then_set(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "mine.yaml"
    path.write_text("split:\n  eps_bw: 0.0\n", encoding="utf-8")
    from_file = figures(capsys, *SHORT, "--duration", "0.3", "--config", str(path))
    from_set = figures(capsys, *SHORT, "--duration", "0.3", "--set", "split.eps_bw=0")
    assert from_file == from_set
    back = figures(
        capsys, *SHORT, "--duration", "0.3", "--config", str(path), "--set", "split.eps_bw=0.05"
    )
    assert back == figures(capsys, *SHORT, "--duration", "0.3")


def test_missing_config_exits_2_naming_the_path(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    path = tmp_path / "nowhere.yaml"
    status, out, err = run(capsys, *SHORT, "--config", str(path))
    assert (status, out) == (2, "")
    assert str(path) in err


def test_malformed_yaml_exits_2_with_the_line(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("period_s: 0.001\nsplit:\n  eps_bw: [1, 2\n  eps_th: 3\n", encoding="utf-8")
    status, out, err = run(capsys, *SHORT, "--config", str(path))
    assert (status, out) == (2, "")
    assert str(path) in err
    assert re.search(r"line [0-9]+", err)


def test_config_with_a_bad_key_names_it(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "typo.yaml"
    path.write_text("split:\n  eps_bq: 0.0\n", encoding="utf-8")
    status, _, err = run(capsys, *SHORT, "--config", str(path))
    assert status == 2
    assert "split.eps_bq" in err and str(path) in err


# -- the move's arguments ----------------------------------------------------------------------


def test_move_is_required(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, err = run(capsys, "--from", "0.05")
    assert (status, out) == (2, "")
    assert "--move" in err


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["--move", "nan"], "--move"),
        (["--move", "inf"], "--move"),
        (["--move", "abc"], "--move"),
        (["--move", "0.1", "--from", "nan"], "--from"),
        (["--move", "0.1", "--duration", "0"], "--duration"),
        (["--move", "0.1", "--duration", "-1"], "--duration"),
        (["--move", "0.1", "--duration", "nan"], "--duration"),
    ],
)
def test_bad_move_arguments_exit_2(
    capsys: pytest.CaptureFixture[str], argv: list[str], option: str
) -> None:
    status, out, err = run(capsys, *argv)
    assert (status, out) == (2, "")
    assert option in err


def test_negative_numbers_in_exponent_form(capsys: pytest.CaptureFixture[str]) -> None:
    doc = figures(capsys, "--move", "-1e-3", "--from", "0", "--duration", "0.3")
    assert doc["cycles"] == 301
    want = simulate(Config(), -1e-3, 0.0, 0.3).metrics
    assert doc == want
    doc = figures(capsys, "--move", "-1.5e-3", "--from", "-1e-3", "--duration", "0.05")
    assert doc == simulate(Config(), -1.5e-3, -1e-3, 0.05).metrics


def test_human_output(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, err = run(capsys, *SHORT)
    assert status == 0, err
    lines = out.splitlines()
    assert any(line.startswith("settle time") for line in lines)
    final = [line for line in lines if line.startswith("final error")]
    assert len(final) == 1 and "µm" in final[0]
    doc = simulate(Config(), 0.0501, 0.05).metrics
    assert f"{doc['final_error'] * 1e6:+.3f}" in final[0]
    assert str(doc["cycles"]) in out
    assert not out.lstrip().startswith("{")


# -- a real process --------------------------------------------------------------------------


def test_subprocess_python_m_dmcd_cli_simulate() -> None:
    path = [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
    done = subprocess.run(
        [sys.executable, "-m", "dmcd.cli", "simulate", *SHORT, "--json"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert doc == simulate(Config(), 0.0501, 0.05).metrics  # the same bits in another process


def test_canlog_writes_a_log_that_python_can_reads_back(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    import can

    path = tmp_path / "move.asc"
    status, out, err = run(capsys, *SHORT, "--canlog", str(path))
    assert status == 0, err
    assert f"wrote            {path}" in out
    assert "virtual CAN" in out and "no anomalies" in out
    frames = list(can.LogReader(str(path)))
    assert sum(1 for m in frames if m.arbitration_id == 0x080) >= 300  # one SYNC a cycle


def test_canlog_and_bus_arguments_are_checked(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    status, _, err = run(capsys, *SHORT, "--canlog", str(tmp_path / "x.txt"))
    assert status == 2 and "--canlog must end in .asc, .blf, .log" in err
    status, _, err = run(capsys, *SHORT, "--bus", "direct", "--canlog", str(tmp_path / "x.asc"))
    assert status == 2 and "--canlog needs a CAN bus" in err
    status, _, err = run(capsys, *SHORT, "--bus", "socketcan")
    assert status == 2 and "--bus" in err
    direct = figures(capsys, *SHORT, "--bus", "direct")
    assert direct["bus"] == "direct"
