"""``--help`` a user can work from: every flag described with its default, errors in the verb's usage."""

import argparse

import pytest

from occprophet.cli import build_parser, main


def _verbs(parser: argparse.ArgumentParser, prefix=()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _verbs(sub, (*prefix, name))
    if prefix:
        yield " ".join(prefix), parser


def test_every_flag_of_every_verb_says_what_it_does():
    undocumented = [f"{verb} {action.option_strings[0]}" for verb, parser in _verbs(build_parser())
                    for action in parser._actions
                    if action.option_strings and action.help in (None, "")]
    assert undocumented == []


def test_help_shows_defaults_and_the_products_description(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "300")  # argparse wraps at the terminal width
    with pytest.raises(SystemExit):
        main(["--help"])
    top = capsys.readouterr().out
    assert "camera-only 4D occupancy forecasting" in top and "default preset" in top
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    train = capsys.readouterr().out
    assert "(default: cpu-demo)" in train and "(default: outputs/ray)" in train
    # the run flags come from RunSpec: each shows its field's default
    from occprophet.cli_run import RUN_FLAGS
    from occprophet.train.run_spec import RunSpec

    for name in RUN_FLAGS:
        default = RunSpec.model_fields[name].default
        if default is not None and default is not False:
            assert f"(default: {default})" in train, name


def test_a_misspelt_flag_after_a_verb_prints_that_verbs_usage(capsys):
    with pytest.raises(SystemExit) as exited:
        main(["train", "--wokers", "2"])
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: occprophet train ")
    assert err.strip().endswith("occprophet train: error: unrecognized arguments: --wokers 2")
