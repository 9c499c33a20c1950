"""``colmap-cd``: keep a COLMAP map up to date from the localisation queries a VPS receives.

Every command is declared once (``COMMANDS``, the stages from ``registry.STAGES``) with the
options classes its flags and arguments come from: each field's help, unit, default and
choices (``options.option``). Only the command that is run has its options classes imported,
so ``colmap-cd --help`` and a usage error need none of the pipeline's libraries.

Exit status: 0 done; 1 the workspace cannot be written (a full disk, a read-only folder) or an
unexpected failure; 2 bad input or usage, or an earlier stage missing; 130 interrupted (Ctrl-C);
141 the reader of the output closed it (``colmap-cd runs WS | head``).
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import importlib
import json
import logging
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from colmap_cd import __version__, registry
from colmap_cd.errors import InputError, StorageError, WorkerDiedError
from colmap_cd.options import field_flag

log = logging.getLogger("colmap_cd")

EXIT_STORAGE, EXIT_INPUT, EXIT_WORKER, EXIT_INTERRUPTED, EXIT_CLOSED_PIPE = 1, 2, 3, 130, 141
EXIT_STATUS = ("Exit status: 0 done, 1 the workspace cannot be written, 2 bad input or a missing earlier stage, "
               "3 a worker process died, 130 interrupted, 141 the reader of the output closed it.")

#: Flags renamed since 0.1: what to use instead (so a script's old flag gets a precise error).
RENAMED_FLAGS = {
    "--max-distance": "--max-distance-m (metres, as before)",
    "--max-angle": "--max-angle-deg (degrees; it was radians)",
    "--max-error": "--max-error-px (pixels, as before)",
    "--radius": "--radius-px in detect, --radius-m in propagate (as before)",
    "--min-depth": "--min-depth-m (metres, as before)",
    "--guided-search": "--guided-search-px (pixels, as before)",
    "--no-combine": "--no-combine-sides",
    "--num-workers": "--workers",
    "--min-changed-fraction": "evidence --min-confidence (3D point states are fused from every pair's votes)",
}
EXECUTOR_FIELDS = ("num_workers", "executor", "scheduler", "write_batch")
OPTION = "option:"  # the prefix of generated options' dests: option:<index of its class>:<field>
METAVARS = {"px": "PX", "m": "METRES", "degrees": "DEGREES", "s": "SECONDS", "int": "N", "float": "X",
            "str": "TEXT", "Path": "PATH", "tuple": "LIST"}


@dataclass(frozen=True)
class Flags:
    """An options class a command takes (``module:Class``, or a factory function building it):
    each of its fields a flag or an argument. ``skip``: fields without one; ``without_map``: no
    flags for the fields that need a workspace's 3D points; ``shown``: ``module:NAME`` of a dict
    of the defaults the factory uses instead of the class's; ``title``: their group in --help."""

    cls: str
    factory: str = ""
    skip: tuple[str, ...] = ()
    without_map: bool = False
    shown: str = ""
    title: str = ""

    def load(self):
        return _load(self.cls)


@dataclass(frozen=True)
class Command:
    """A command as typed (``queries add``), its one-line summary, the handler in this module
    (``run(args, *options)`` -> exit status) and the options classes of its flags."""

    name: str
    summary: str
    run: str
    flags: tuple[Flags, ...] = ()
    workspace: bool = True  # WS and --database, --image-path, --sparse
    stage: str = ""  # a stage of the registry: --config and its TOML table

    def options(self, args) -> list:
        """The command's options objects from parsed arguments: each class's defaults < the
        values given (< --config's table for a stage, between them)."""
        if self.stage:
            return [stage_options_from_args(self.stage, args)]
        out = []
        for index, spec in enumerate(self.flags):
            cls = spec.load()
            values = given_options(args, index)
            if "progress" in cls.__dataclass_fields__:
                values["progress"] = not args.quiet
            out.append((_load(spec.factory) if spec.factory else cls)(**values))
        return out


def _load(path: str):
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def _stage_command(s: registry.StageSpec) -> Command:
    return Command(s.name, s.summary, "cmd_stage", (Flags(f"{s.module_path}:{s.options}",
                                                          skip=() if s.parallel else EXECUTOR_FIELDS),),
                   stage=s.name)


# In the order a user meets them: set up, the pipeline (registry order), results, tools.
COMMANDS = (
    Command("init", "validate a COLMAP workspace and create the cd_ tables", "cmd_init",
            (Flags("colmap_cd.colmap.workspace:InitOptions"),)),
    Command("queries add", "ingest a batch of query images with their VPS poses", "cmd_queries_add",
            (Flags("colmap_cd.stages.queries:QueryBatchOptions"),)),
    Command("run", "initialise if needed, ingest a batch and run every stage on it", "cmd_run",
            (Flags("colmap_cd.tools.run:BatchOptions"),)),
    *(_stage_command(s) for s in registry.STAGES),
    Command("changes", "3D point states and significantly changed map images", "cmd_changes",
            (Flags("colmap_cd.stages.evidence:ChangesOptions"),)),
    Command("status", "counts of map and query images and of the cd_ tables", "cmd_status"),
    Command("runs", "the recorded runs and the options each ran with", "cmd_runs",
            (Flags("colmap_cd.tools.run:RunsOptions"),)),
    Command("watch", "process the batches dropped in an inbox as they arrive (run on each, releases as asked)",
            "cmd_watch", (Flags("colmap_cd.tools.watch:WatchInbox"), Flags("colmap_cd.tools.watch:WatchOptions"))),
    Command("release", "the next version of the map: the filtered model (re-mapped with --remap), its manifest "
            "and changelog, in WS/releases/current", "cmd_release",
            (Flags("colmap_cd.tools.releases:ReleaseOptions", skip=EXECUTOR_FIELDS),)),
    Command("versions", "the map's versions, the current one marked", "cmd_versions",
            (Flags("colmap_cd.tools.releases:VersionsOptions"),)),
    Command("diff", "3D points and images removed, added and changed between two map versions", "cmd_diff",
            (Flags("colmap_cd.tools.releases:DiffOptions"),)),
    Command("checkout", "write a map version as a COLMAP model, as released", "cmd_checkout",
            (Flags("colmap_cd.tools.releases:CheckoutOptions"),)),
    Command("rollback", "make an earlier map version current again (the later ones are kept, withdrawn)",
            "cmd_rollback", (Flags("colmap_cd.tools.releases:RollbackOptions"),)),
    Command("report", "a static HTML report of the workspace", "cmd_report",
            (Flags("colmap_cd.tools.report:ReportOptions"),)),
    Command("evaluate masks", "fwIOU, mIOU, F1 of pair or master change masks", "cmd_evaluate_masks",
            (Flags("colmap_cd.tools.evaluate:EvaluateMasksOptions"),)),
    Command("evaluate points", "precision, recall, F1 of the changed 3D points", "cmd_evaluate_points",
            (Flags("colmap_cd.tools.evaluate:EvaluatePointsOptions"),)),
    Command("evaluate localization", "the paper's localisation table", "cmd_evaluate_localization",
            (Flags("colmap_cd.tools.localize:EvaluateLocalizationOptions"),), workspace=False),
    Command("localize", "localise query images against a COLMAP model", "cmd_localize",
            (Flags("colmap_cd.tools.localize:LocalizeInputs"),
             Flags("colmap_cd.tools.localize:LocalizeOptions", skip=EXECUTOR_FIELDS[1:])), workspace=False),
    Command("compare", "change mask of one photo against another of the same place (no workspace)", "cmd_compare",
            (Flags("colmap_cd.tools.compare:CompareOptions"),
             Flags("colmap_cd.kernel.pair_inputs:DetectOptions", factory="colmap_cd.tools.compare:compare_options",
                   skip=EXECUTOR_FIELDS + ("batch_size",), without_map=True,
                   shown="colmap_cd.tools.compare:COMPARE_DEFAULTS", title="change detection (the detect kernel)")),
            workspace=False),
    Command("demo", "the whole mission on the sample street, with its report", "cmd_demo",
            (Flags("colmap_cd.tools.demo:DemoOptions"),), workspace=False),
    Command("synth", "build the synthetic street sample with its ground truth", "cmd_synth",
            (Flags("colmap_cd.tools.synth.build:SynthTarget"), Flags("colmap_cd.tools.synth.build:SynthOptions")),
            workspace=False),
)
#: Commands with subcommands: their one-line summaries.
GROUPS = {"queries": "manage query batches (queries add)",
          "evaluate": "evaluate results against ground truth (masks, points, localization)"}
BY_NAME = {c.name: c for c in COMMANDS}


class Parser(argparse.ArgumentParser):
    """No abbreviated flags; every error names the command it belongs to and its usage."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)


def _workspace(args):
    from colmap_cd.colmap.workspace import Workspace
    return Workspace.at(args.workspace, args.database, args.image_path, args.sparse)


def _add_workspace_args(p: argparse.ArgumentParser):
    p.add_argument("workspace", type=Path, metavar="WS", help="COLMAP workspace folder")
    p.add_argument("--database", type=Path, metavar="FILE", help="database path (default: WS/database.db)")
    p.add_argument("--image-path", type=Path, metavar="DIR", help="map image folder (default: WS/images)")
    p.add_argument("--sparse", type=Path, metavar="DIR", help="map model folder (default: WS/sparse/0)")


def _shown(value) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, tuple):
        return ",".join(map(str, value)) or "none"
    return "none" if value in (None, "") else str(value)


def _option_help(f, default) -> str:
    md = f.metadata
    if default is dataclasses.MISSING:
        return md.get("help", "")
    unit = f" {md['unit']}" if md.get("unit") and default not in (None, "") else ""
    return f"{md.get('help', '')} (default: {_shown(default)}{unit})"


def _comma_list(text: str) -> tuple:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def _field_kind(f) -> str:
    kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "str")
    return kind.split(" |")[0]


def _field_type(f):
    return {"int": int, "float": float, "tuple": _comma_list, "Path": Path}.get(_field_kind(f), str)


def add_options(p: argparse.ArgumentParser, cls, index: int = 0, skip=(), defaults: dict | None = None,
                prefix: str = "", title: str | None = None, without_map: bool = False) -> None:
    """A flag or argument for every field of the options class ``cls`` (nested options classes
    get their fields' flags prefixed with the field's name); values land in
    ``option:INDEX:NAME`` only when given, so that a config file's value stands otherwise.
    ``defaults``: shown instead of the class's (compare's)."""
    group = p.add_argument_group(title) if title else p
    defaults = defaults or {}
    for f in dataclasses.fields(cls):
        md = f.metadata
        if f.name in skip or not md.get("cli", True) or (without_map and md.get("needs_map")):
            continue
        default = defaults.get(f.name, f.default)
        if f.default_factory is not dataclasses.MISSING:
            nested = f.default_factory()
            if dataclasses.is_dataclass(nested):
                add_options(p, type(nested), index, prefix=f"{prefix}{f.name}.", title=f"{f.name} options")
                continue
            default = nested
        dest = f"{OPTION}{index}:{prefix}{f.name}"
        kind = _field_kind(f)
        metavar = md.get("metavar") or METAVARS.get(md.get("unit")) or METAVARS.get(kind, kind.upper())
        if md.get("positional"):
            optional = default is not dataclasses.MISSING
            group.add_argument(dest, type=_field_type(f), metavar=metavar, help=_option_help(f, default),
                               **({"nargs": "?", "default": default} if optional else {}))
            continue
        flag = "--" + f"{prefix}{field_flag(f).lstrip('-')}".replace(".", "-").replace("_", "-")
        required = default is dataclasses.MISSING or md.get("required")
        kwargs = dict(dest=dest, default=argparse.SUPPRESS, required=required,
                      help=_option_help(f, dataclasses.MISSING if required else default))
        if kind == "bool":
            # A flag that is off unless given; a stage's bools also turn off what a config turned on.
            negatable = default is True or hasattr(cls, "result_options")
            group.add_argument(flag, action=argparse.BooleanOptionalAction if negatable else "store_true", **kwargs)
            continue
        if md.get("choices"):
            kwargs["choices"] = md["choices"]
        else:
            kwargs["metavar"] = metavar
        if md.get("repeat"):
            kwargs["action"] = "append"
        group.add_argument(flag, type=str if md.get("repeat") else _field_type(f), **kwargs)


def given_options(args, index: int = 0) -> dict:
    """The generated options of one class given on the command line: {field: value}, nested
    options as {field: {field: value}}."""
    out = {}
    head = f"{OPTION}{index}:"
    for key, value in vars(args).items():
        if key.startswith(head):
            *outer, name = key[len(head):].split(".")
            target = out
            for part in outer:
                target = target.setdefault(part, {})
            target[name] = tuple(value) if isinstance(value, list) else value
    return out


def _merge(config: dict, given: dict) -> dict:
    """given over config, nested tables merged."""
    out = dict(config)
    for key, value in given.items():
        out[key] = {**out.get(key, {}), **value} if isinstance(value, dict) else value
    return out


def stage_options_from_args(name: str, args):
    """A stage's options: its defaults < its table in --config < the flags given."""
    from colmap_cd.config import read_config, stage_options
    config = read_config(args.config) if getattr(args, "config", None) else {}
    values = _merge(config.get(name, {}), given_options(args))
    return stage_options(name, {name: values}, {"progress": not args.quiet})


def _named_command(argv) -> str | None:
    """The command ``argv`` names (``queries add``), None when it names none."""
    words = [a for a in argv if not a.startswith("-")][:2]
    if not words:
        return None
    return " ".join(words) if words[0] in GROUPS else words[0]


def build_parser(argv=None) -> Parser:
    """The command line. With ``argv``, only the command it names gets its flags (and imports
    its options classes); the others are listed by name and summary. Without: every command
    whole (the docs' reference, the tests)."""
    wanted = None if argv is None else _named_command(argv)
    parser = Parser(prog="colmap-cd", description=__doc__.split("\n\n")[0].split(": ", 1)[1],
                    epilog=f"Each command's own flags: colmap-cd COMMAND --help. {EXIT_STATUS}")
    parser.add_argument("--version", action="version", version=f"colmap_cd {__version__}")
    common = Parser(add_help=False)
    common.add_argument("--quiet", action="store_true", help="no progress bars or info messages")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=Parser)
    groups = {}
    for command in COMMANDS:
        group, _, name = command.name.rpartition(" ")
        where = sub
        if group:
            if group not in groups:
                g = sub.add_parser(group, help=GROUPS[group], description=GROUPS[group])
                groups[group] = g.add_subparsers(dest=f"{group}_command", required=True, metavar="WHAT",
                                                 parser_class=Parser)
            where = groups[group]
        whole = argv is None or command.name == wanted
        p = where.add_parser(name, parents=[common] if whole else [], help=command.summary,
                             description=command.summary, epilog=EXIT_STATUS if whole else None,
                             add_help=whole)
        if whole:
            _add_command_args(p, command)
        p.set_defaults(command_spec=command, parser=p)
    return parser


def _add_command_args(p: argparse.ArgumentParser, command: Command) -> None:
    if command.workspace:
        _add_workspace_args(p)
    if command.stage:
        p.add_argument("--config", type=Path, metavar="FILE.toml",
                       help=f"options from the [{command.stage}] table of a TOML file (keys as the flags); flags win")
    for index, spec in enumerate(command.flags):
        add_options(p, spec.load(), index, skip=spec.skip, defaults=_load(spec.shown) if spec.shown else None,
                    title=spec.title or None, without_map=spec.without_map)


def _parse(argv):
    """Parse; an unknown flag is reported by the command it was given to, with its usage (and
    the new name of a renamed flag)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args, extra = parser.parse_known_args(argv)
    if extra:
        command = getattr(args, "parser", parser)
        renamed = [f"{flag} is now {RENAMED_FLAGS[flag]}" for flag in (e.split("=")[0] for e in extra)
                   if flag in RENAMED_FLAGS]
        command.error("; ".join(renamed) if renamed else f"unrecognized arguments: {' '.join(extra)}")
    return args


def command_options(argv) -> list:
    """The options objects a command line gives its command (what it would run with)."""
    args = _parse(argv)
    return args.command_spec.options(args)


def cmd_stage(args, options) -> int:
    """Any stage command: its options from the flags, its run, its one-line summary."""
    stage = args.command_spec.stage
    counts = registry.spec(stage).main(_workspace(args), options)
    if counts.get("skipped"):
        print(f"{stage}: nothing changed since its last run")
        return 0
    for line in registry.spec(stage).load().summary(counts, options):
        print(line)
    return 0






















def cmd_init(args, options) -> int:
    from colmap_cd import api
    summary = api.init(_workspace(args), options)
    if summary["upgraded"]:
        u = summary["upgraded"]
        print(f"{args.workspace}: upgraded the pre-3.12 database as COLMAP 3.12+ does ({u['rigs']} trivial rigs, "
              f"{u['frames']} trivial frames); the original is kept as {u['backup']}")
    if summary["database_created"]:
        c = summary["database_created"]
        print(f"{args.workspace}: no database; wrote {c['path']} from the model ({c['cameras']} cameras, "
              f"{c['images']} images, their points2D as keypoints)")
    view = summary["sift_view"]
    if view is not None:
        why = f" ({summary['sift_view_reason']})" if summary["sift_view_reason"] else ""
        print(f"{args.workspace}: SIFT view of the map{why}: {view['keypoints']} keypoints, "
              f"{100 * view['share_seen']:.1f} % of its {view['points3D']} 3D points seen "
              f"({view['observations_tied']} of {view['observations']} observations tied, median reprojection "
              f"error {view['median_reprojection_px']} px)")
        if view.get("view_points"):
            print(f"{args.workspace}: {view['view_points']} 3D points of the view's own, triangulated from "
                  f"{view['view_point_observations']} of its keypoints that stand for no observation (they judge "
                  f"the map's points around them)")
    agreement = summary["feature_agreement"]
    if agreement is not None:
        print(f"{args.workspace}: {agreement['images']} map images re-extracted as queries will be: "
              f"{100 * agreement['keypoints_within']:.1f} % of their {agreement['keypoints']} keypoints within "
              f"0.5 px, {100 * agreement['descriptors_agree']:.1f} % of those with the same descriptor")
        if not agreement["agree"] and agreement["matchable"]:
            print(f"{args.workspace}: the map was extracted with other options or another SIFT (COLMAP 3.8's gives "
                  f"this), but {100 * agreement['matched']:.1f} % of its keypoints are found again by matching, as "
                  f"queries' will be: nothing needs doing")
        elif not agreement["agree"]:
            log.warning("only %.1f %% of the map's keypoints are found again by matching a re-extraction: queries "
                        "will find fewer matches with this map (align rejects more pairs). Pass the options the map "
                        "was extracted with (--extraction-options FILE), or re-build the map from features extracted "
                        "by %s (docs/your-own-map.md)", 100 * agreement["matched"], agreement["extractor"])
    verb = {"created": "created", "migrated": "migrated", "current": "already initialised:"}[summary["schema"]]
    print(f"{args.workspace}: {verb} cd_ schema version {summary['schema_version']}; "
          f"{summary['map_images']} map images, {summary['points3D']} 3D points")
    return 0


def cmd_queries_add(args, options) -> int:
    from colmap_cd.stages.queries import add_queries
    result = add_queries(_workspace(args), options)
    print(f"batch {result.batch}: added {len(result.added)} queries, skipped {len(result.skipped)} "
          "already ingested")
    for name in result.skipped:
        log.info("skipped (already ingested): %s", name)
    return 0


def cmd_status(args) -> int:
    from colmap_cd import api
    st = api.status(_workspace(args))
    print(f"workspace      {args.workspace}")
    print(f"map images     {st['map_images']}")
    print(f"query images   {st['query_images']}")
    print(f"3D points      {st['points3D']}")
    for table, n in st["tables"].items():
        print(f"{table:<22} {n}")
    return 0


def cmd_compare(args, o, kernel) -> int:
    from colmap_cd import api
    r = api.compare(o, kernel)
    aligned = "identity" if r["num_inliers"] is None else f"{r['alignment']}, {r['num_inliers']} inliers"
    (ka, kb), (ca, cb), (ua, ub) = r["num_keypoints"], r["num_changed"], r["num_unchanged"]
    print(f"{o.out}: {100 * r['changed_fraction']:.1f} % of {o.image_a.name} changed (alignment {aligned}; "
          f"keypoints changed/unchanged A {ca}/{ua} of {ka}, B {cb}/{ub} of {kb})")
    if "scores" in r:
        s = r["scores"]
        print(f"against {o.gt}: F1 {s['F1']:.3f}, precision {s['precision']:.3f}, recall {s['recall']:.3f}")
    return 0


def cmd_report(args, options) -> int:
    from colmap_cd.tools.report import write_report
    result = write_report(_workspace(args), options)
    print(f"report: {result['index']} ({result['pairs']} pairs, {result['masters']} master masks, "
          f"{result['pages']} pages)")
    return 0


def cmd_changes(args, o) -> int:
    import csv

    from colmap_cd import api
    result = api.changes(_workspace(args), o)
    if result["stale"]:
        log.warning("votes, batches or master masks changed since the 3D point states were fused: run "
                    "'colmap-cd evidence'")
    if o.format == "json":
        print(json.dumps(result, indent=1))
        return 0
    if o.format == "ply":  # api.changes wrote it
        states = "changed, unchanged, unknown" if o.state == "all" else o.state
        print(f"{o.out}: {len(result['points'])} 3D points ({states}), coloured by state")
        return 0
    rows = result[o.list]
    if o.format == "csv":
        writer = csv.DictWriter(sys.stdout, fieldnames=list(rows[0]) if rows else ["image_id"], lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        return 0
    s = result["summary"]
    print(f"{s['points_changed']} of {s['points3D']} 3D points changed, {s['points_unchanged']} unchanged, "
          f"{s['points_unknown']} unknown ({s['points_with_votes']} with votes); {s['significant_images']} of "
          f"{s['map_images']} map images significantly changed (>= {100 * result['significant_fraction']:g} % of "
          "their 3D-backed features)")
    if o.list == "images":
        print("| image | 3D features | on changed points | share |\n|---|---|---|---|")
        for r in rows:
            if r["significant"]:
                print(f"| {r['name']} | {r['features_3d']} | {r['changed']} | {r['fraction']:.3f} |")
    else:
        print("| point3D_id | x | y | z | state | confidence | source | votes changed |\n"
              "|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['point3D_id']} | {r['x']:.2f} | {r['y']:.2f} | {r['z']:.2f} | {r['state']} | "
                  f"{r['confidence']:.3f} | {r['source']} | {r['votes_changed']}/{r['votes_total']} |")
    return 0


def cmd_localize(args, inputs, options) -> int:
    from colmap_cd import api
    c = api.localize(inputs, options)
    print(f"localized {c['localized']} of {c['queries']} queries ({c['failed']} failed), median "
          f"{c['median_inliers']:.0f} inliers; poses {c['poses']}, log {c['log']}")
    return 0


def cmd_evaluate_localization(args, o) -> int:
    from colmap_cd import api
    r = api.evaluate_localization(o.poses, o.gt, o.names)
    if o.json:
        print(json.dumps(r, indent=1))
        return 0
    print(f"{r['localized']} of {r['queries']} queries localized")
    print("| queries | median inliers | median error (m) | 0-1 m | 1-3 m | > 3 m | median rotation (deg) | s/query |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {r['queries']} | {r['median_inliers']:.0f} | {r['median_error_m']:.3f} | {100 * r['within_1m']:.1f} % | "
          f"{100 * r['within_1_3m']:.1f} % | {100 * r['beyond_3m']:.1f} % | {r['median_rotation_deg']:.3f} | "
          f"{r['seconds_per_query']:.2f} |")
    return 0


def cmd_run(args, options) -> int:
    from colmap_cd.tools.run import run_batch
    result = run_batch(_workspace(args), options)
    s = result["summary"]
    print(f"batch {result['batch']}: {s['queries']} queries, {s['pairs']} pairs, {s['aligned']} aligned, "
          f"{s['masks']} with masks, {s['master_masks']} master masks, {s['points_changed']} changed 3D points "
          f"({s['points_changed_direct']} in master masks, {s['points_changed_indirect']} propagated from them), "
          f"{s['significant_images']} significantly changed images")
    print("| stage | did | seconds |\n|---|---|---|")
    for stage, (counts, seconds) in result["stages"].items():
        did = "skipped (nothing changed)" if counts == {"skipped": True} else ", ".join(
            f"{k} {v}" for k, v in counts.items() if isinstance(v, (int, float)) and not isinstance(v, bool))
        print(f"| {stage} | {did} | {seconds:.1f} |")
    return 0


def cmd_runs(args, options) -> int:
    from colmap_cd import api
    runs = api.runs(_workspace(args))
    if options.json:
        print(json.dumps(runs, indent=1))
        return 0
    print("| run | stage | status | started | finished | options |\n|---|---|---|---|---|---|")
    for r in runs:
        print(f"| {r['run_id']} | {r['stage']} | {r['status']} | {r['started_at']} | {r['finished_at'] or ''} | "
              f"{json.dumps(r['options'], sort_keys=True)} |")
    return 0


def cmd_release(args, options) -> int:
    from colmap_cd.tools import releases
    c = releases.main(_workspace(args), options)
    folder = releases.current_folder(_workspace(args))
    if c.get("nothing_changed"):
        print(f"the map has not changed since version {c['current']}: no new version ({folder})")
        return 0
    print(f"version {c['version']} (from {c['parent']}): {c['points3D_removed']} 3D points removed, "
          f"{c['points3D_added']} added, {c['images_added']} images added, {c['significantly_changed_map_images']} "
          f"map images significantly changed; {c['stored_bytes']:,} bytes stored; {folder}")
    return 0


def cmd_versions(args, options) -> int:
    from colmap_cd.tools import releases
    rows = releases.versions(_workspace(args))
    if options.json:
        print(json.dumps(rows, indent=1))
        return 0
    print("| version | status | from | created | images | 3D points | removed | added | stored bytes |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        mark = " (current)" if r["current"] else ""
        print(f"| {r['version']}{mark} | {r['status']} | {'' if r['parent'] is None else r['parent']} | "
              f"{r['created_at'] or ''} | {r['counts']['images']} | {r['counts']['points3D']} | "
              f"{r.get('points3D_removed', '')} | {r.get('points3D_added', '')} | {r['stored_bytes']:,} |")
    return 0


def cmd_diff(args, o) -> int:
    from colmap_cd.tools import releases
    d = releases.diff(_workspace(args), o.a, o.b)
    if o.json:
        print(json.dumps(d, indent=1))
        return 0
    print(f"from version {o.a} to {o.b}:")
    for what in ("points3D", "images"):
        print(f"  {what:<9} {len(d[what]['removed'])} removed, {len(d[what]['added'])} added, "
              f"{len(d[what]['changed'])} changed")
    return 0


def cmd_checkout(args, o) -> int:
    from colmap_cd.tools import releases
    release = releases.checkout(_workspace(args), o.version, o.out, o.overwrite, o.text)
    counts = release.manifest["counts"] if release is not None else None
    what = (f"{counts['images']} images, {counts['points3D']} 3D points, checksums as released" if counts
            else "the workspace's own model")
    print(f"{o.out}: map version {o.version} ({what})")
    return 0


def cmd_rollback(args, o) -> int:
    from colmap_cd.tools import releases
    withdrawn = releases.rollback(_workspace(args), o.version)
    print(f"map version {o.version} is current again; withdrawn: "
          f"{', '.join(map(str, withdrawn)) or 'none'} (kept: 'colmap-cd versions' lists them)")
    return 0


def cmd_watch(args, inbox, options) -> int:
    from colmap_cd.tools.watch import watch
    watch(_workspace(args), inbox.inbox, options, report=lambda line: print(line, flush=True))
    return 0


def cmd_evaluate_masks(args, o) -> int:
    from colmap_cd import api
    r = api.evaluate_masks(_workspace(args), o)
    if o.json:
        print(json.dumps(r, indent=1))
        return 0
    unit = "pairs" if r["masks"] == "pair" else "map images"
    print(f"{r['side']}-side {r['masks']} masks: {r['num_masks']} masks of {r['num_images']} images, "
          f"{r['region']} region, pooled per {r['per']}")
    print("| | fwIOU | mIOU | F1 | precision | recall |\n|---|---|---|---|---|---|")
    for label, sc in (("pooled", r["pooled"]), (f"mean over {unit}", r["mean_over_masks"])):
        print(f"| {label} | {sc['fwIOU']:.3f} | {sc['mIOU']:.3f} | {sc['F1']:.3f} | "
              f"{sc['precision']:.3f} | {sc['recall']:.3f} |")
    return 0


def cmd_evaluate_points(args, o) -> int:
    from colmap_cd import api
    from colmap_cd.tools.evaluate import POINT_SOURCES
    result = api.evaluate_points(_workspace(args), o.gt)
    if o.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"changed 3D points: {result['points_changed_truth']} of {result['points_scored']} scored points "
          f"are truly changed ({result['nuisance_left_out']} nuisance points left out)")
    print("| source | predicted | precision | recall | F1 |\n|---|---|---|---|---|")
    for source in (*POINT_SOURCES, "all"):
        sc = result[source]
        print(f"| {source} | {sc['predicted']} | {sc['precision']:.3f} | {sc['recall']:.3f} | {sc['F1']:.3f} |")
    return 0


def cmd_demo(args, options) -> int:
    from colmap_cd.tools.demo import run_demo
    result = run_demo(options)
    m, s = result["metrics"], result["batch"]["summary"]
    points = m["changed_points"]
    print(f"demo: {s['queries']} queries, {s['aligned']} of {s['pairs']} pairs aligned, {s['master_masks']} master "
          f"masks, {s['points_changed']} changed 3D points "
          f"({s['points_changed_direct']} in master masks), {s['significant_images']} significantly changed map images")
    master = "none" if m["master_masks_F1"] is None else f"{m['master_masks_F1']:.3f}"
    print(f"change masks F1: pairs (map side) {m['pair_masks_map_F1']:.3f}, master masks {master}; "
          f"changed 3D points precision {points['precision']:.3f}, recall {points['recall']:.3f}")
    print("| map | localised | median inliers | median error (m) |\n|---|---|---|---|")
    for label, r in result["localization"].items():
        print(f"| {label} | {r['localized']}/{r['queries']} | {r['median_inliers']:.0f} | {r['median_error_m']:.3f} |")
    print(f"report: {result['report']}  ({result['seconds']:.0f} s)")
    return 0


def cmd_synth(args, target, options) -> int:
    from colmap_cd.tools.synth.build import build_dataset
    started = time.time()
    summary = build_dataset(target.output, options)
    print(f"{target.output}: {summary['num_map_images']} map images, {summary['num_queries']} queries, "
          f"{summary['num_points3D']} 3D points ({summary['points3D_state_counts']['changed']} changed), "
          f"median {summary['median_verified_matches_per_map_pair']:.0f} verified matches per map pair, "
          f"{time.time() - started:.1f} s")
    return 0


# The errors of a workspace that cannot take more writes: a full disk or quota, a read-only
# filesystem, no permission.
STORAGE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM}


def _storage_error(e: Exception, args) -> str | None:
    """The one-line message of a storage error, None for other errors."""
    if isinstance(e, StorageError):
        where, reason = e.path, e.message
    elif isinstance(e, OSError) and e.errno in STORAGE_ERRNOS:
        where, reason = e.filename or getattr(args, "workspace", ""), e.strerror
    else:
        return None
    return (f"{where}: {reason}; the database keeps what was committed before (each batch of results is "
            "one transaction): free space or make the workspace writable, and run again")


def _quiet_closed_pipe() -> int:
    """The reader of our output went away (``| head``): no traceback, and no second error when
    Python flushes stdout at exit."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return EXIT_CLOSED_PIPE


def main(argv=None) -> int:
    args = _parse(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(levelname)s: %(message)s")
    # COLMAP's own INFO/WARNING log lines are progress chatter here; errors still show. glog reads
    # GLOG_minloglevel when pycolmap loads (here and in workers); one loaded already is told.
    os.environ.setdefault("GLOG_minloglevel", "2")
    if "pycolmap" in sys.modules:
        sys.modules["pycolmap"].logging.minloglevel = sys.modules["pycolmap"].logging.ERROR
    try:
        command = args.command_spec
        if command.workspace:
            # Every workspace command starts by opening WS's database: a wrong WS, the commonest
            # mistake, is told before the stages and their libraries load.
            # init writes a database for a model folder that has none.
            database = Path(args.database or Path(args.workspace) / "database.db")
            sparse = Path(args.sparse or Path(args.workspace) / "sparse" / "0")
            if not database.is_file() and not (command.run == "cmd_init" and sparse.is_dir()):
                raise InputError("no such database", path=database)
        options = command.options(args)
        status = globals()[command.run](args, *options)
        sys.stdout.flush()  # a closed pipe shows here, not at exit, where it would be a traceback
        return status
    except InputError as e:
        print(f"colmap-cd: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except (OSError, StorageError) as e:
        if isinstance(e, BrokenPipeError):
            return _quiet_closed_pipe()
        message = _storage_error(e, args)
        if message is None:
            raise
        print(f"colmap-cd: error: {message}", file=sys.stderr)
        return EXIT_STORAGE
    except WorkerDiedError as e:
        print(f"colmap-cd: error: {e}; what was committed stays, the next run goes on from there", file=sys.stderr)
        return EXIT_WORKER
    except KeyboardInterrupt:
        # A second Ctrl-C while we say so is ignored; the handler comes back after, for a caller
        # of main() in its own process (an ignored SIGINT would also reach every child it starts).
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            print("colmap-cd: interrupted; what was committed stays, the next run goes on from there", file=sys.stderr)
        finally:
            signal.signal(signal.SIGINT, previous)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
