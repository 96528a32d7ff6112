"""foda_jax.flag_types: bad flag values are one line naming the flag and the expected form."""
from __future__ import annotations

import argparse

import pytest

from foda_jax import flag_types as F


def parse(argv):
    p = F.OneLineParser(prog="x")
    p.add_argument("--steps", type=F.integer)
    p.add_argument("--gamma", type=F.number)
    p.add_argument("--lr", type=F.positive)
    p.add_argument("--ups", type=F.nonnegative)
    p.add_argument("--eta0", type=F.positive_list)
    p.add_argument("--hidden", type=F.integer_list)
    return p.parse_args(argv)


@pytest.mark.parametrize("argv, words", [
    (["--steps", "abc"], ["argument --steps: expected an integer, got 'abc'"]),
    (["--gamma", "nan"], ["--gamma", "expected a finite number, got 'nan'"]),
    (["--lr=-1e-3"], ["--lr", "> 0", "'-1e-3'"]),
    (["--ups", "inf"], ["--ups", "finite", "'inf'"]),
    (["--eta0", ",,"], ["--eta0", "',,'"]),
    (["--eta0", "5,inf"], ["--eta0", "finite"]),
    (["--eta0", "5,5.0"], ["--eta0", "lists 5 twice"]),
    (["--hidden", "16,"], ["--hidden", "integers", "'16,'"]),
])
def test_bad_values_are_one_line(capsys, argv, words):
    with pytest.raises(SystemExit) as e:
        parse(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ")
    for w in words:
        assert w in err


def test_good_values():
    a = parse(["--steps", "5", "--gamma", "0.9", "--lr", "3e-4", "--ups", "0", "--eta0", "5, 10", "--hidden", "8,4"])
    assert (a.steps, a.gamma, a.lr, a.ups, a.eta0, a.hidden) == (5, 0.9, 3e-4, 0.0, [5.0, 10.0], (8, 4))
    assert isinstance(F.OneLineParser(), argparse.ArgumentParser)


def test_a_run_inside_its_warmup_is_warned_in_one_line(tmp_path, capsys):
    from foda_jax import cli, flags
    from foda_jax.config import Config

    assert flags.warmup_warning(Config(total_steps=2000, warmup_steps=1000)) is None
    assert flags.warmup_warning(Config(total_steps=500, warmup_steps=1000)).startswith(
        "warning: the run's 500 env steps end inside its 1000 random warm-up steps")
    rc = cli.main(["--env=pendulum", "--steps=400", "--warmup=1000", "--hidden=8,8", "--batch-size=8",
                   "--buffer-size=1000", "--fast-size=10", "--chunk-steps=200", "--eval-episodes=1",
                   "--no-progress", "--run-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 0 and err.count("warning: the run's 400 env steps end inside its 1000 random warm-up") == 1


def test_help_in_sections_and_usage_names_the_script(monkeypatch):
    import sys

    from foda_jax import cli, flags

    text = cli.parser().format_help()
    at = [text.index(f"\n{name}:\n") for name in flags.SECTIONS]
    assert at == sorted(at)
    task, training, logging, ckpt, perf = (text[a:b] for a, b in zip(at, at[1:] + [len(text)]))
    assert "--env ENV" in task and "--eta0" in task and "--steps" in training and "--eval-every" in logging
    assert "--resume RUN_DIR" in ckpt and "--checkpoint-every" in ckpt and "--matmul-dtype" in perf
    assert text.startswith("usage: python -m foda_jax.train ")
    monkeypatch.setattr(sys, "argv", ["/venv/bin/foda-train", "--help"])
    assert cli.parser().format_usage().startswith("usage: foda-train ")


def test_one_flag_name_per_idea_across_the_tools():
    # the tools spell an idea as foda-train and foda-compare do; an older
    # spelling still parses to the same value but is not in --help
    import contextlib
    import io

    from experiments.campaign import __main__ as campaign
    from foda_jax import cli, compare, evaluate
    from foda_jax.analysis import agreement, plot

    def help_of(main, *argv):
        out = io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
            main([*argv, "--help"])
        return out.getvalue()

    assert "--eval-episodes" in cli.parser().format_help()
    ev = help_of(evaluate.main, "RUN")
    assert "--eval-episodes" in ev and "--episodes" not in ev.replace("--eval-episodes", "") and "RUN_DIR" in ev
    assert "--bootstrap-reps" in help_of(compare.main)
    for text in (help_of(plot.main), help_of(agreement.main), help_of(campaign.main, "page")):
        assert "--bootstrap-reps" in text and "--reps" not in text.replace("--bootstrap-reps", ""), text
    assert "RUN_DIR" in help_of(plot.main) and "RUN_DIR_A" in help_of(agreement.main)
    assert "results_dir" not in help_of(plot.main)
    # the older spellings: the same values
    p = evaluate.parser()
    assert p.parse_args(["D", "--episodes", "7"]).episodes == p.parse_args(["D", "--eval-episodes", "7"]).episodes == 7
    assert p.parse_args(["D"]).episodes == 10
