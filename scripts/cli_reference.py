"""Write docs/cli-reference.md, every command's flags with their defaults and units, from the
parser the command line is built from (the stage options' fields). tests/test_docs.py checks that
the committed file is current.

    .venv/bin/python scripts/cli_reference.py [OUT]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from colmap_cd.cli import build_parser

HEADER = """# colmap-cd command reference

Generated from the command line itself (`python scripts/cli_reference.py`); behaviour, errors and
conventions are in [cli.md](cli.md). The stage commands' flags come from their options classes: in a
TOML file given to `--config`, the keys are the flags without their dashes (`[align]` `min-inliers = 80`).
Every command also takes `--quiet` (no progress bars or info messages) and `-h/--help`.
"""


def _subcommands(parser: argparse.ArgumentParser, prefix: str):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                full = f"{prefix} {name}".strip()
                nested = [a for a in sub._actions if isinstance(a, argparse._SubParsersAction)]
                if nested:
                    yield from _subcommands(sub, full)
                else:
                    yield full, helps.get(name, ""), sub


def _flags(action) -> str:
    if action.option_strings:
        flags = ", ".join(f"`{f}`" for f in action.option_strings)
    else:
        flags = f"`{action.metavar or action.dest}`"
    if action.choices and not isinstance(action, argparse.BooleanOptionalAction):
        flags += " " + "\\|".join(map(str, action.choices))
    elif action.option_strings and action.nargs != 0 and not isinstance(action, argparse.BooleanOptionalAction):
        flags += f" {action.metavar or action.dest.upper()}"
    return flags


def reference() -> str:
    out = [HEADER]
    for name, summary, parser in _subcommands(build_parser(), ""):
        out.append(f"\n## `colmap-cd {name}`\n\n{summary}\n\n| flag | what it is |\n|---|---|")
        for action in parser._actions:
            if action.dest in ("help", "quiet") or action.help == argparse.SUPPRESS:
                continue
            text = (action.help or "").replace("|", "\\|").replace("\n", " ")
            if action.required:
                text += " (required)"
            out.append(f"| {_flags(action)} | {text} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    out = Path(argv[0]) if argv else Path(__file__).resolve().parent.parent / "docs" / "cli-reference.md"
    out.write_text(reference(), encoding="utf-8")
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
