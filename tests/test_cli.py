"""The command line's own behaviour: version, verbosity flags, progress without a terminal."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from ncs import cli, progress
from schemas.versions import versions

ROOT = Path(__file__).resolve().parents[1]


def test_version_names_ours_and_what_it_runs_on() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "ncs.cli", "--version"], capture_output=True, text=True, cwd=ROOT
    )
    assert r.returncode == 0, r.stderr
    line = r.stdout.strip()
    assert "\n" not in line
    v = versions()
    assert line.startswith(f"ncs-cosim {v['ncs-cosim']} (")
    for pkg in ("casadi", "eclipse-zenoh", "mcap", "numpy"):
        assert f"{pkg} {v[pkg]}" in line


@pytest.mark.parametrize("flags", [["-q"], ["-v"], ["-vv"], ["--quiet"]])
def test_verbosity_flags_work_after_the_sub_command(flags, tmp_path, capsys) -> None:
    out = tmp_path / "x.csv"
    scenario = str(ROOT / "scenarios" / "round-robin.toml")
    assert cli.main(["simulate", scenario, "--ticks", "6", "--csv", str(out), *flags]) == 0
    assert cli.main([*flags, "simulate", scenario, "--ticks", "6", "--csv", str(out)]) == 0
    assert out.read_text().startswith("loop,")


def test_without_a_terminal_progress_is_a_line_every_few_seconds(capsys, monkeypatch) -> None:
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    shown = progress.progress(5000, "ncs run")
    assert isinstance(shown, progress._Lines) and shown.every_s == progress.LINE_EVERY_S
    lines = progress._Lines(5000, "ncs run", "tick", every_s=0.0)
    lines.set(0)  # start-up: nothing to say yet
    assert capsys.readouterr().err == ""
    lines.set(1000)
    lines.set(2500)
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0] == "ncs run: 1000/5000 ticks (20 %)"  # no rate before a second point
    m = re.fullmatch(r"ncs run: 2500/5000 ticks \(50 %\), (\d+) ticks/s, ETA (.+)", err[1])
    assert m, err


def test_on_a_terminal_the_bar_waits_for_the_first_progress(monkeypatch, capsys) -> None:
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    bar = progress.progress(5000, "ncs run")
    assert isinstance(bar, progress._Bar)
    bar.set(0)
    assert bar._bar is None  # start-up shows no 0/5000 with an ETA of hours
    bar.set(10)
    assert bar._bar is not None and bar._bar.n == 10
    bar.close()


@pytest.mark.parametrize(
    "argv,sub",
    [
        (["run", "s.toml"], "run"),
        (["-v", "run", "s.toml"], "run"),
        (["--version"], None),
        (["-q", "simulate", "run.toml"], "simulate"),
        ([], None),
    ],
)
def test_the_console_script_finds_the_sub_command(argv, sub) -> None:
    from ncs.entry import subcommand

    assert subcommand(argv) == sub


@pytest.mark.integration
def test_ncs_run_from_the_console_script_quietly(tmp_path) -> None:
    """The installed ``ncs`` (ncs.entry: the forkserver started before the command line is
    imported) runs a real bus run; with -q it prints the result line and nothing else."""
    out = tmp_path / "rr.mcap"
    script = Path(sys.executable).with_name("ncs")
    r = subprocess.run(
        [
            str(script),
            "-q",
            "run",
            str(ROOT / "scenarios" / "round-robin.toml"),
            "--ticks",
            "6",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    assert re.fullmatch(
        r"ncs run: 6 ticks of 3 loops in [\d.]+ s \(start-up [\d.]+ s\), recorded \S+\n", r.stdout
    )
    from recording.reader import open_recording

    assert open_recording(out).metadata()["recorder"]["count_check"] == "ok"


def test_ncs_run_from_the_console_script_keeps_its_exit_code_and_message(tmp_path) -> None:
    """The console script leaves ``ncs run`` without the interpreter's teardown: the exit
    code and the error still come out, and the output is piped, so it must be flushed."""
    script = Path(sys.executable).with_name("ncs")
    r = subprocess.run(
        [str(script), "run", str(tmp_path / "none.toml"), "--out", str(tmp_path / "x.mcap")],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert r.stderr.startswith("ncs run: ") and "none.toml" in r.stderr, r.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_a_mistyped_name_gets_a_suggestion(tmp_path, capsys) -> None:
    """Scenario keys, models and loops: the closest allowed name, then all of them."""
    text = (ROOT / "scenarios" / "round-robin.toml").read_text(encoding="utf-8")
    bad = tmp_path / "typo.toml"
    bad.write_text(text.replace("[run]\n", "[run]\ntiks = 5\n", 1), encoding="utf-8")
    assert cli.main(["simulate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "run.tiks: unknown key; did you mean 'ticks'? (allowed: " in err
    assert (
        cli.main(["simulate", str(ROOT / "scenarios" / "paper.toml"), "--loops", "alg1-nomnal"])
        == 2
    )
    err = capsys.readouterr().err
    assert "no loop named 'alg1-nomnal'; did you mean 'alg1-nominal'? (loops: " in err
    assert cli.main(["simulate", str(ROOT / "scenarios" / "paper.toml"), "--loops", "zzz"]) == 2
    assert "did you mean" not in capsys.readouterr().err  # nothing close: only the list


def test_bare_ncs_prints_its_help(capsys) -> None:
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: ncs ") and "examples:" in out
    for name in ("simulate", "run", "inspect", "view", "plot", "sweep"):
        assert f"    {name} " in out


def test_every_command_has_a_description_help_for_each_argument_and_examples(capsys) -> None:
    import argparse

    parser = cli.build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert set(sub.choices) == set(cli.EXAMPLES)
    for name, sp in sub.choices.items():
        assert sp.description and len(sp.description.split()) >= 8, name
        for action in sp._actions:
            assert action.help and action.help != argparse.SUPPRESS, (name, action.dest)
        examples = [ln for ln in sp.format_help().splitlines() if ln.startswith(f"  ncs {name}")]
        assert 2 <= len(examples) <= 3 or (name == "router" and len(examples) == 1), name
        with pytest.raises(SystemExit) as exc:  # -h works and exits 0
            cli.main([name, "-h"])
        assert exc.value.code == 0
        assert "examples:\n  ncs " in capsys.readouterr().out


def test_a_mistyped_command_gets_a_suggestion(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["inpsect", "x.mcap"])
    assert exc.value.code == 2
    assert "no command 'inpsect'; did you mean 'inspect'?" in capsys.readouterr().err


def test_quiet_simulate_prints_the_result_line_only(tmp_path, capsys) -> None:
    scenario = str(ROOT / "scenarios" / "round-robin.toml")
    out = tmp_path / "q.mcap"
    assert cli.main(["-q", "simulate", scenario, "--ticks", "6", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 1, lines
    assert re.fullmatch(rf".*: 6 ticks, 3 loops, \d+ ms; recorded {re.escape(str(out))}", lines[0])
    assert cli.main(["simulate", scenario, "--ticks", "6"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 2 + 3  # result, heading, a row per loop


def test_a_node_process_polled_from_two_threads_at_once_gives_both_its_exit_code(tmp_path):
    """multiprocessing reads a forkserver child's exit code from a pipe on the first poll that
    finds it readable: of two threads polling at once, one read the code and the other the
    pipe's end, which it took for a dead forkserver (255). A test that watched the nodes from a
    thread of its own so made the launcher report "process recorder failed (exit 0)" once.
    Each child here exits 0 (``ncs --help``); two threads poll it as fast as they can."""
    import threading

    from ncs.launch.forkserver import NodeProcess

    seen: list[int] = []
    for i in range(20):
        proc = NodeProcess("ncs.cli", ["--help"], log_path=tmp_path / f"{i}.log", env={})
        go = threading.Barrier(2)

        def poll(proc=proc, go=go) -> None:
            go.wait()
            while (code := proc.poll()) is None:
                pass
            seen.append(code)

        threads = [threading.Thread(target=poll) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert proc.wait(0) == 0
    assert seen == [0] * 40
