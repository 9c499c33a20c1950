"""Fields of options classes that say what the command line, the TOML config and the docs show
of them (``option``): the command line is generated from them (``cli.add_options``)."""

from __future__ import annotations

from dataclasses import MISSING, field
from pathlib import Path


def option(default=MISSING, help: str = "", *, unit: str = "", choices: tuple = (), flag: str = "",
           runtime: bool = False, cli: bool = True, factory=MISSING, metavar: str = ""):
    """A field of an options class with what the command line and the docs show of it: its help,
    unit and choices, its flag (default ``--`` and the field's name with dashes; also the key
    of its TOML option), and whether it only changes how a run goes, not its results
    (``runtime``: not compared between runs). ``cli=False``: no flag (set by the command)."""
    metadata = {"help": help, "unit": unit, "choices": tuple(choices), "flag": flag, "runtime": runtime,
                "cli": cli, "metavar": metavar}
    if factory is not MISSING:
        return field(default_factory=factory, metadata=metadata)
    return field(default=default, metadata=metadata)


def field_flag(f) -> str:
    """The flag of a dataclass field (see ``option``)."""
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def resolved_spec(spec: str) -> str:
    """A backend spec with its path resolved (``labels:DIR``, ``torchscript:PATH``): one folder or
    file however it was spelt, so that results recorded with it are not done again."""
    kind, sep, path = spec.partition(":")
    if sep and kind in ("labels", "torchscript") and path:
        return f"{kind}:{Path(path).expanduser().resolve()}"
    return spec
