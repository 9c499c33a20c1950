"""Every flag is declared once, in an options class: the command line repeats no default, every
flag changes the options it feeds, and every help screen says what its command does."""

import argparse
import ast
import dataclasses
from pathlib import Path

import pytest

from colmap_cd import cli

CLI_SOURCE = Path(cli.__file__).read_text()


def _parser_of(command: cli.Command) -> argparse.ArgumentParser:
    parser = cli.build_parser()
    found = []

    def walk(p):
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    if sub.get_default("command_spec") is command:
                        found.append(sub)
                    walk(sub)
    walk(parser)
    return found[0]


def _value(action, kind):
    if kind is int:
        return "3"
    if kind is float:
        return "0.5"
    return "/tmp/x" if kind is Path else "b"


def _base_argv(command: cli.Command, parser) -> list[str]:
    """The command with its arguments and required flags."""
    argv = command.name.split()
    for action in parser._actions:
        if action.option_strings and action.required:
            argv += [action.option_strings[0], _value(action, action.type)]
        elif not action.option_strings and action.dest not in ("help",) and action.nargs != "?":
            argv.append(_value(action, action.type))
    return argv


def _changed(action, default):
    """Arguments that set the flag's option to something other than its default."""
    flag = action.option_strings[0]
    if isinstance(action, argparse.BooleanOptionalAction):
        return [action.option_strings[1]] if default else [flag]
    if action.nargs == 0:
        return [flag]
    if action.choices:
        return [flag, next(c for c in action.choices if c != default)]
    if action.type is int:
        return [flag, str((default or 0) + 1)]
    if action.type is float:
        return [flag, str(default * 0.9 if default and 0 < default < 1 else (default or 0) + 0.5)]
    if action.type is Path:
        return [flag, "/tmp/elsewhere"]
    if flag in ("--from", "--pairs"):  # pairs files: one that is there
        return [flag, __file__]
    if action.type is cli._comma_list:  # class names, or numbers (--segment-scales)
        return [flag, "250" if "SCALE" in str(action.metavar) else "sky"]
    return [flag, "a=b" if action.metavar == "LABEL=RESULTS" else "tcp://h:1" if "HOST" in str(action.metavar)
            else "torchscript:/tmp/m.pt" if flag == "--global" else "labels:/tmp" if action.metavar == "BACKEND"
            else "other"]


def _default_of(command, dest):
    index, _, name = dest[len(cli.OPTION):].partition(":")
    cls = command.flags[int(index)].load()
    *outer, name = name.split(".")
    for part in outer:
        cls = cls.__dataclass_fields__[part].default_factory
    f = cls.__dataclass_fields__[name]
    shown = command.flags[int(index)].shown
    defaults = cli._load(shown) if shown else {}
    return defaults.get(name, f.default)


@pytest.mark.parametrize("command", cli.COMMANDS, ids=lambda c: c.name)
def test_every_flag_changes_the_options_it_feeds(command):
    parser = _parser_of(command)
    base = _base_argv(command, parser)
    before = cli.command_options(base)
    for action in parser._actions:
        if not action.dest.startswith(cli.OPTION) or not action.option_strings or action.required:
            continue
        changed = _changed(action, _default_of(command, action.dest))
        if action.dest.endswith(":executor"):
            changed += ["--scheduler", "tcp://h:8786"]  # dask needs its scheduler
        if command.name == "changes" and changed[0] == "--out":
            changed += ["--format", "ply"]  # the file ply writes
        after = cli.command_options(base + changed)
        assert after != before, (command.name, action.option_strings)


def test_watch_and_run_take_a_dask_scheduler():
    for name in ("watch", "run"):
        argv = [*name.split(), "WS", *(["INBOX"] if name == "watch" else ["--images", "i", "--poses", "p"])]
        (*_, options) = cli.command_options(argv + ["--executor", "dask", "--scheduler", "tcp://h:8786"])
        assert (options.executor, options.scheduler) == ("dask", "tcp://h:8786")


def test_the_command_line_repeats_no_declared_default():
    """cli.py sets no default of its own (argparse's default=, or a value typed into a help)."""
    tree = ast.parse(CLI_SOURCE)
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument":
            for kw in node.keywords:
                if kw.arg == "default":
                    assert ast.unparse(kw.value) in ("argparse.SUPPRESS", "default"), ast.unparse(node)
    declared = set()
    for command in cli.COMMANDS:
        for spec in command.flags:
            for f in dataclasses.fields(spec.load()):
                if isinstance(f.default, (int, float)) and not isinstance(f.default, bool) and f.default not in (0, 1):
                    declared.add(f.default)
    literals = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, (int, float))
                and not isinstance(n.value, bool)}
    # exit statuses and percentages are the command line's own numbers
    assert not (declared & literals) - {2, 3, 100, 130, 141}, declared & literals


def test_every_help_screen_has_a_description():
    def walk(p, name):
        yield name, p
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub_name, sub in action.choices.items():
                    yield from walk(sub, f"{name} {sub_name}")
    for name, p in walk(cli.build_parser(), "colmap-cd"):
        assert p.description and "\n" not in p.description.strip(), name


def test_no_help_string_types_a_default():
    for command in cli.COMMANDS:
        for spec in command.flags:
            for f in dataclasses.fields(spec.load()):
                assert "(default" not in f.metadata.get("help", ""), (command.name, f.name)
