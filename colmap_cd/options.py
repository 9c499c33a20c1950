"""Options classes and their fields: what the command line, the TOML config and the docs show of
each field (``option``; the command line is generated from them, ``cli.add_options``), and the
base every stage's options share (``StageOptions``: workers, executor, progress)."""

from __future__ import annotations

import json
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

from colmap_cd.errors import InputError

#: Where a stage's work units run (stages/executors.py implements each).
EXECUTORS = ("local", "dask")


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


@dataclass
class StageOptions:
    """Base of the stages' options. Fields with ``runtime`` metadata do not change results, so
    they are not compared between runs. Values are checked at construction (``check``)."""

    num_workers: int = option(0, "worker processes on this machine; 0: every core", flag="--workers",
                              runtime=True)
    write_batch: int = option(64, "results written per transaction", runtime=True)
    progress: bool = option(True, runtime=True, cli=False)  # --quiet turns it off
    executor: str = option("local", "where work units run: local, a process pool here; dask, the workers of a "
                           "dask.distributed cluster", choices=EXECUTORS, runtime=True)
    scheduler: str = option("", "with --executor dask: the scheduler's address", metavar="tcp://HOST:8786",
                            runtime=True)

    def __post_init__(self):
        self.require("num_workers", self.num_workers >= 0, "must be at least 0 (0: every core)")
        self.require("write_batch", self.write_batch >= 1, "must be at least 1")
        self.require("executor", self.executor in EXECUTORS, f"must be one of {', '.join(EXECUTORS)}")
        self.require("scheduler", self.executor != "dask" or bool(self.scheduler),
                     "is needed with --executor dask (the address dask-scheduler prints, tcp://host:8786)")
        self.check()

    def check(self) -> None:
        """Stage-specific checks (``self.require``); the base has none."""

    @classmethod
    def flag(cls, name: str) -> str:
        """The command-line flag of a field: ``--`` and its name with dashes, unless its
        metadata names another."""
        return field_flag(cls.__dataclass_fields__[name])

    def require(self, name: str, ok: bool, rule: str) -> None:
        if not ok:
            raise InputError(f"{self.flag(name)} {rule}, got {getattr(self, name)!r}")

    def result_options(self) -> dict:
        """The options that decide the results, JSON-ready (as recorded in cd_runs)."""
        out = {f.name: v for f, v in ((f, getattr(self, f.name)) for f in fields(self))
               if not f.metadata.get("runtime")}
        out = {k: asdict(v) if hasattr(v, "__dataclass_fields__") else v for k, v in out.items()}
        return json.loads(json.dumps(out))  # tuples become lists, as they read back from cd_runs
