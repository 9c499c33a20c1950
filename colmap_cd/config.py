"""Stage options from TOML files (``--config``): a table per stage, its keys the stage's flags
without their dashes (``[align]`` ``min-inliers = 80``); defaults < the table < the flags given."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from colmap_cd import registry
from colmap_cd.errors import InputError
from colmap_cd.options import field_flag

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

#: Options the commands set themselves, not a config file.
COMMAND_KEYS = ("progress", "output", "overwrite")


def config_keys(cls) -> dict[str, str]:
    """{TOML key: field name} of an options class: each field's flag without its dashes,
    with dashes or underscores (``max-error-px`` or ``max_error_px``)."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.name in COMMAND_KEYS or not f.metadata.get("cli", True):
            continue
        key = field_flag(f).lstrip("-")
        out[key] = out[key.replace("-", "_")] = f.name
    return out


def read_config(path: Path) -> dict[str, dict]:
    """{stage: {field: value}} from a TOML file; unknown tables or keys are an InputError
    naming them."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such config file", path=path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"not valid TOML ({e})", path=path) from None
    out = {}
    for stage, table in data.items():
        if stage not in registry.BY_NAME:
            raise InputError(f"unknown table [{stage}] (one of {', '.join(registry.BY_NAME)})", path=path)
        if not isinstance(table, dict):
            raise InputError(f"[{stage}] must be a table of options", path=path)
        keys = config_keys(registry.spec(stage).options_class)
        unknown = sorted(set(table) - set(keys))
        if unknown:
            known = sorted(k for k in keys if "_" not in k or k.replace("_", "-") not in keys)
            raise InputError(f"[{stage}] has unknown option {unknown[0]!r} (known: {', '.join(known)})", path=path)
        out[stage] = {keys[k]: v for k, v in table.items()}
    return out


def stage_options(stage: str, config: dict, overrides: dict) -> object:
    """The options of one stage: dataclass defaults < config table < overrides."""
    cls = registry.spec(stage).options_class
    values = {**config.get(stage, {}), **overrides}
    try:
        return cls(**values)
    except TypeError as e:
        raise InputError(f"[{stage}]: {e}") from None
