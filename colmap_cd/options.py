"""Options classes and their fields: what the command line, the TOML config and the docs show of
each field (``option``; the command line is generated from them, ``cli.add_options``), and the
bases the stages' options share (``ExecutorOptions``, ``StageOptions``: workers, executor, progress)."""

from __future__ import annotations

import json
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

from colmap_cd.errors import InputError

#: Where a stage's work units run (stages/executors.py implements each).
EXECUTORS = ("local", "dask")


def option(default=MISSING, help: str = "", *, unit: str = "", choices: tuple = (), flag: str = "",
           runtime: bool = False, cli: bool = True, factory=MISSING, metavar: str = "", positional: bool = False,
           repeat: bool = False, needs_map: bool = False, required: bool = False):
    """A field of an options class with what the command line and the docs show of it: its help,
    unit and choices, its flag (default ``--`` and the field's name with dashes; also the key
    of its TOML option), and whether it only changes how a run goes, not its results
    (``runtime``: not compared between runs). ``cli=False``: no flag (set by the command).
    No default, or ``required``: the command line requires it (``required`` keeps a default for
    classes that inherit defaulted fields; ``check`` refuses it). ``positional``: an argument, not a flag;
    ``repeat``: a flag given once per value (a tuple); ``needs_map``: it needs a workspace's 3D
    points (``compare``, which has none, shows no flag for it)."""
    metadata = {"help": help, "unit": unit, "choices": tuple(choices), "flag": flag, "runtime": runtime,
                "cli": cli, "metavar": metavar, "positional": positional, "repeat": repeat, "needs_map": needs_map,
                "required": required}
    if factory is not MISSING:
        return field(default_factory=factory, metadata=metadata)
    return field(default=default, metadata=metadata)


def option_of(cls, name: str):
    """The field ``name`` of the options class ``cls`` again, for another class that takes the
    same value (declared once: its default, help and flag)."""
    f = cls.__dataclass_fields__[name]
    if f.default_factory is not MISSING:
        return field(default_factory=f.default_factory, metadata=f.metadata)
    return field(default=f.default, metadata=f.metadata)


# Fields that several options classes share, declared once.
def workers_option():
    return option(0, "worker processes on this machine; 0: every core", flag="--workers", runtime=True)


def progress_option():
    return option(True, runtime=True, cli=False)  # --quiet turns it off


def json_option():
    return option(False, "print JSON instead of a table")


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


class Options:
    """Base of every command's options: values are checked at construction (``check``), and a
    bad one is an input error naming its flag."""

    def __post_init__(self):
        self.check()

    def check(self) -> None:
        """The class's checks (``self.require``); the base has none."""

    @classmethod
    def flag(cls, name: str) -> str:
        """The command-line flag of a field: ``--`` and its name with dashes, unless its
        metadata names another."""
        return field_flag(cls.__dataclass_fields__[name])

    def require(self, name: str, ok: bool, rule: str) -> None:
        if not ok:
            raise InputError(f"{rule}, got {getattr(self, name)!r}", flag=self.flag(name))


@dataclass(kw_only=True)
class ExecutorOptions(Options):
    """Where work units run: the base of the stages' options and of the commands that run the
    stages (run, watch). Its fields are keyword-only, so subclasses may add required ones."""

    num_workers: int = workers_option()
    executor: str = option("local", "where work units run: local, a process pool here; dask, the workers of a "
                           "dask.distributed cluster", choices=EXECUTORS, runtime=True)
    scheduler: str = option("", "with --executor dask: the scheduler's address", metavar="tcp://HOST:8786",
                            runtime=True)
    progress: bool = progress_option()

    def __post_init__(self):
        self.require("num_workers", self.num_workers >= 0, "must be at least 0 (0: every core)")
        self.require("executor", self.executor in EXECUTORS, f"must be one of {', '.join(EXECUTORS)}")
        self.require("scheduler", self.executor != "dask" or bool(self.scheduler),
                     "is needed with --executor dask (the address dask-scheduler prints, tcp://host:8786)")
        self.check()


@dataclass
class StageOptions(ExecutorOptions):
    """Base of the stages' options. Fields with ``runtime`` metadata do not change results, so
    they are not compared between runs."""

    write_batch: int = option(64, "results written per transaction", runtime=True)

    def __post_init__(self):
        self.require("write_batch", self.write_batch >= 1, "must be at least 1")
        super().__post_init__()

    def result_options(self) -> dict:
        """The options that decide the results, JSON-ready (as recorded in cd_runs)."""
        out = {f.name: v for f, v in ((f, getattr(self, f.name)) for f in fields(self))
               if not f.metadata.get("runtime")}
        out = {k: asdict(v) if hasattr(v, "__dataclass_fields__") else v for k, v in out.items()}
        return json.loads(json.dumps(out))  # tuples become lists, as they read back from cd_runs
