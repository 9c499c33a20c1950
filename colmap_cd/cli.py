"""``colmap-cd``: keep a COLMAP map up to date from the localisation queries a VPS receives.

The stage commands (pairs, align, detect, aggregate, describe, propagate, export, remap) and their
flags are generated from the stage declarations (``registry.STAGES``) and their options
classes: each option's help, unit, default and choices come from its field (``options.option``).

Exit status: 0 done; 1 the workspace cannot be written (a full disk, a read-only folder) or an
unexpected failure; 2 bad input or usage, or an earlier stage missing; 130 interrupted (Ctrl-C);
141 the reader of the output closed it (``colmap-cd runs WS | head``).
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import json
import logging
import os
import signal
import sqlite3
import sys
import time
from pathlib import Path

from colmap_cd import __version__, registry
from colmap_cd.errors import InputError
from colmap_cd.options import field_flag

log = logging.getLogger("colmap_cd")

EXIT_STORAGE, EXIT_INPUT, EXIT_INTERRUPTED, EXIT_CLOSED_PIPE = 1, 2, 130, 141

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
#: Fields of the detect kernel that need a workspace's 3D points: compare has no such flags.
NEEDS_MAP = ("min_depth_m", "parallax", "query_parallax", "query_parallax_px", "probe_rejected", "probe_search_px",
             "probe_min_matches", "probe_guided_search_px", "probe_margin_px", "probe_max_view_angle_deg",
             "probe_max_distance_m", "probe_max_angle_deg")
EXECUTOR_FIELDS = ("num_workers", "executor", "scheduler", "write_batch")
OPTION = "option:"  # the prefix of generated options' dests
METAVARS = {"px": "PX", "m": "METRES", "degrees": "DEGREES"}


class Parser(argparse.ArgumentParser):
    """No abbreviated flags; every error names the command it belongs to and its usage."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)


def _workspace(args):
    from colmap_cd.colmap.workspace import Workspace
    return Workspace.at(args.workspace, args.database, args.image_path, args.sparse)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _add_workspace_args(p: argparse.ArgumentParser):
    p.add_argument("workspace", type=Path, metavar="WS", help="COLMAP workspace folder")
    p.add_argument("--database", type=Path, help="database path (default: WS/database.db)")
    p.add_argument("--image-path", type=Path, help="map image folder (default: WS/images)")
    p.add_argument("--sparse", type=Path, help="map model folder (default: WS/sparse/0)")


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
    if "(default:" in md.get("help", ""):
        return md["help"]
    unit = f" {md['unit']}" if md.get("unit") and default not in (None, "") else ""
    return f"{md.get('help', '')} (default: {_shown(default)}{unit})"


def _comma_list(text: str) -> tuple:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def _field_type(f):
    kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "str")
    return {"int": int, "float": float, "tuple": _comma_list}.get(kind.split(" |")[0], str)


def add_options(p: argparse.ArgumentParser, cls, skip=(), defaults: dict | None = None, prefix: str = "",
                title: str | None = None) -> None:
    """A flag for every field of the options class ``cls`` (nested options classes get their
    fields' flags prefixed with the field's name); values land in ``option:NAME`` only when
    given, so that a config file's value stands otherwise. ``defaults``: shown instead of the
    class's (compare's)."""
    group = p.add_argument_group(title) if title else p
    defaults = defaults or {}
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.metadata.get("cli", True):
            continue
        default = defaults.get(f.name, f.default if f.default is not dataclasses.MISSING else None)
        if f.default_factory is not dataclasses.MISSING:
            nested = f.default_factory()
            if dataclasses.is_dataclass(nested):
                add_options(p, type(nested), prefix=f"{prefix}{f.name}.", title=f"{f.name} options")
                continue
        flag = "--" + f"{prefix}{field_flag(f).lstrip('-')}".replace(".", "-").replace("_", "-")
        kwargs = dict(dest=OPTION + prefix + f.name, default=argparse.SUPPRESS, help=_option_help(f, default))
        if f.type in ("bool", bool):
            group.add_argument(flag, action=argparse.BooleanOptionalAction, **kwargs)
            continue
        if f.metadata.get("choices"):
            kwargs["choices"] = f.metadata["choices"]
        if not f.metadata.get("choices"):
            kind = _field_type(f).__name__.replace("_comma_list", "LIST").upper()
            kwargs["metavar"] = f.metadata.get("metavar") or METAVARS.get(f.metadata.get("unit"), kind)
        group.add_argument(flag, type=_field_type(f), **kwargs)


def given_options(args) -> dict:
    """The generated options given on the command line: {field: value}, nested options as
    {field: {field: value}}."""
    out = {}
    for key, value in vars(args).items():
        if key.startswith(OPTION):
            *outer, name = key[len(OPTION):].split(".")
            target = out
            for part in outer:
                target = target.setdefault(part, {})
            target[name] = value
    return out


def _merge(config: dict, given: dict) -> dict:
    """given over config, nested tables merged."""
    out = dict(config)
    for key, value in given.items():
        out[key] = {**out.get(key, {}), **value} if isinstance(value, dict) else value
    return out


def stage_options_from_args(name: str, args):
    """A stage's options: its defaults < its table in --config < the flags given."""
    from colmap_cd.tools.run import read_config, stage_options
    config = read_config(args.config) if getattr(args, "config", None) else {}
    given = given_options(args)
    values = _merge(config.get(name, {}), given)
    return stage_options(name, {name: values}, {"progress": not args.quiet})


def cmd_stage(args) -> int:
    """Any stage command: its options from the flags, its run, its one-line summary."""
    spec = registry.spec(args.stage)
    options = stage_options_from_args(args.stage, args)
    counts = spec.main(_workspace(args), options)
    if counts.get("skipped"):
        print(f"{args.stage}: nothing changed since its last run")
        return 0
    for line in SUMMARIES[args.stage](counts, options):
        print(line)
    return 0


def _pairs_summary(c, o):
    gates = f"within {o.max_distance_m:g} m and {o.max_angle_deg:.4g} degrees"
    how = {"gates": gates, "covisibility": "by co-visibility",
           "hybrid": f"({c.get('queries_with_gated_pairs', 0)} queries {gates}, the others by co-visibility)"}
    yield (f"{c['pairs_found']} pairs {how[o.selection]} for {c['queries_with_pairs']} of {c['queries']} queries, "
           f"{c['pairs_added']} new")


def _align_summary(c, o):
    yield f"aligned {c['aligned']}, rejected {c['rejected']} of {c['pairs']} pairs to do"


def _detect_summary(c, o):
    if not c["pairs"] and not c.get("rejected_pairs"):
        yield "every aligned pair has its change masks already: nothing to do"
        return
    probed = f"; {c['probed']} rejected pairs probed by their VPS poses" if c.get("rejected_pairs") else ""
    yield f"detected changes in {c['detected']} of {c['pairs']} aligned pairs to do{probed}"


def _aggregate_summary(c, o):
    yield (f"{c['master_masks']} master masks ({c['map_images']} map images to do, "
           f"{c['images_below_min_pairs']} with fewer than {o.min_pairs} detected pairs), "
           f"{c['observations_changed']} observations marked changed")


def _describe_summary(c, o):
    yield f"described {c['described']} of {c['map_images']} map images ({c['backend']})"


def _propagate_summary(c, o):
    if not c["master_images"]:
        yield "no master masks: nothing propagated"
        return
    yield (f"{c['observations_indirect']} observations marked indirectly in {c.get('images_marked_indirect', 0)} map "
           f"images from {c['master_images']} master images ({c['observations_direct']} direct)")


def _evidence_summary(c, o):
    dropped = f", batches {', '.join(c['dropped_batches'])} left out" if c["dropped_batches"] else ""
    yield (f"{c['points_changed']} changed, {c['points_unchanged']} unchanged and {c['points_unknown']} unknown 3D "
           f"points from {c['votes']} votes ({c['votes_of_probes']} of rejected pairs) of {c['batches']} batches"
           f"{dropped}; {c['significant_images']} map images significantly changed")


def _export_summary(c, o):
    yield (f"{o.output}: {c['points3D_after']} 3D points ({c['points3D_removed']} removed), "
           f"{c['observations_after']} observations ({c['observations_removed']} removed: "
           f"{c['observations_marked']} marked {c['include']}, the rest on deleted points)")


def _remap_summary(c, o):
    if not c["remapped"]:
        yield f"nothing to re-map: {c['nothing_to_remap']}; {o.output} not written"
        return
    yield (f"{o.output}: {c['new_images']} query images of {c['sites']} sites ({c['area_queries']} in the changed "
           f"area of {c['changed_map_images']} map images) merged with {c['new_points3D']} new 3D points, "
           f"{c['map_points_tied']} map points tied; camera centres {c['median_centre_error_to_vps_after_ba_m']:.3f} m "
           f"from their VPS positions (median); {c['sub_models_dropped']} sub-models dropped")


SUMMARIES = {"pairs": _pairs_summary, "align": _align_summary, "detect": _detect_summary,
             "aggregate": _aggregate_summary, "describe": _describe_summary, "propagate": _propagate_summary,
             "evidence": _evidence_summary, "export": _export_summary, "remap": _remap_summary}


def _add_stage_parser(sub, spec: registry.StageSpec, common) -> None:
    p = sub.add_parser(spec.name, parents=[common], help=spec.summary, description=spec.summary)
    _add_workspace_args(p)
    p.add_argument("--config", type=Path, metavar="FILE.toml",
                   help=f"options from the [{spec.name}] table of a TOML file (keys as the flags); flags win")
    add_options(p, spec.options_class, skip=() if spec.parallel else EXECUTOR_FIELDS)
    p.set_defaults(func=cmd_stage, stage=spec.name, parser=p)


def cmd_init(args) -> int:
    from colmap_cd.colmap.workspace import init_workspace
    options = None
    if args.extraction_options:
        try:
            options = json.loads(Path(args.extraction_options).read_text())
        except FileNotFoundError:
            raise InputError(f"{args.extraction_options}: no such file") from None
        except json.JSONDecodeError as e:
            raise InputError(f"{args.extraction_options}: not valid JSON ({e})") from None
    summary = init_workspace(_workspace(args), options, upgrade=args.upgrade)
    if summary["upgraded"]:
        u = summary["upgraded"]
        print(f"{args.workspace}: upgraded the pre-3.12 database as COLMAP 3.12+ does ({u['rigs']} trivial rigs, "
              f"{u['frames']} trivial frames); the original is kept as {u['backup']}")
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


def cmd_queries_add(args) -> int:
    from colmap_cd.stages.queries import QueryBatchOptions, add_queries
    result = add_queries(_workspace(args), QueryBatchOptions(
        images=args.images, poses=args.poses, intrinsics=args.intrinsics, batch=args.batch,
        num_threads=args.num_threads, progress=not args.quiet))
    print(f"batch {result.batch}: added {len(result.added)} queries, skipped {len(result.skipped)} "
          "already ingested")
    for name in result.skipped:
        log.info("skipped (already ingested): %s", name)
    return 0


def cmd_status(args) -> int:
    from colmap_cd.colmap.workspace import open_workspace
    store, headers = open_workspace(_workspace(args), readonly=True, full_model=False)
    try:
        counts = store.table_counts()
        num_queries = len(store.query_image_ids())
        print(f"workspace      {args.workspace}")
        print(f"map images     {len(headers.images)}")
        print(f"query images   {num_queries}")
        print(f"3D points      {headers.num_points3D}")
        for table, n in counts.items():
            print(f"{table:<22} {n}")
    finally:
        store.close()
    return 0


def cmd_compare(args) -> int:
    import cv2

    from colmap_cd.kernel.alignment import AlignOptions
    from colmap_cd.kernel.metrics import confusion, scores
    from colmap_cd.kernel.segmentation.semantic import semantic_backend
    from colmap_cd.kernel.segmentation.visual import segment_backend
    from colmap_cd.tools.compare import compare_images, overlay, read_image, write_image_atomically
    options = _kernel_options(args)
    a, b = read_image(args.image_a), read_image(args.image_b)
    gt = None
    if args.gt is not None:
        gt = cv2.imread(str(args.gt), cv2.IMREAD_GRAYSCALE)
        if gt is None:
            raise InputError(f"{args.gt}: missing or unreadable ground-truth mask")
        if gt.shape != a.shape[:2]:
            raise InputError(f"{args.gt}: ground truth is {gt.shape[1]}x{gt.shape[0]}, "
                             f"{args.image_a} is {a.shape[1]}x{a.shape[0]}")
    for out in (args.out, args.overlay):
        if out is not None and not out.parent.is_dir():
            raise InputError(f"{out.parent}: no such output folder")
    align_options = None if args.align == "identity" else AlignOptions(model=args.align, min_inliers=args.min_inliers)
    result = compare_images(a, b, options, align=args.align, align_options=align_options,
                            semantics=semantic_backend(options.semantics),
                            segments=segment_backend(options.segments, options.superpixels),
                            names=(args.image_a.name, args.image_b.name))
    write_image_atomically(args.out, result.mask)
    if args.overlay is not None:
        write_image_atomically(args.overlay, overlay(a, b, result.a_from_b, result.mask))
    aligned = "identity" if result.num_inliers is None else f"{result.alignment}, {result.num_inliers} inliers"
    print(f"{args.out}: {100 * result.changed_fraction:.1f} % of {args.image_a.name} changed "
          f"(alignment {aligned}; keypoints changed/unchanged A {result.num_changed[0]}/{result.num_unchanged[0]}"
          f" of {result.num_keypoints[0]}, B {result.num_changed[1]}/{result.num_unchanged[1]} of "
          f"{result.num_keypoints[1]})")
    if gt is not None:
        s = scores(confusion(gt, result.mask))
        print(f"against {args.gt}: F1 {s['F1']:.3f}, precision {s['precision']:.3f}, recall {s['recall']:.3f}")
    return 0


def cmd_report(args) -> int:
    from colmap_cd.tools.report import ReportOptions, parse_localization, write_report
    localization = parse_localization(args.localization, args.localization_gt)
    result = write_report(_workspace(args), ReportOptions(
        out=args.out, gt=args.gt, localization=localization, localization_gt=args.localization_gt,
        per_page=args.per_page, thumb_width=args.thumb_width, overwrite=args.overwrite,
        num_workers=args.num_workers, progress=not args.quiet))
    print(f"report: {result['index']} ({result['pairs']} pairs, {result['masters']} master masks, "
          f"{result['pages']} pages)")
    return 0


def cmd_changes(args) -> int:
    import csv

    from colmap_cd.stages.evidence import STATES, summarise_changes
    states = STATES if args.state == "all" else (args.state,)
    result = summarise_changes(_workspace(args), args.significant, states=states)
    if result["stale"]:
        log.warning("votes, batches or master masks changed since the 3D point states were fused: run "
                    "'colmap-cd evidence'")
    if args.format == "json":
        print(json.dumps(result, indent=1))
        return 0
    rows = result[args.list]
    if args.format == "csv":
        writer = csv.DictWriter(sys.stdout, fieldnames=list(rows[0]) if rows else ["image_id"], lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        return 0
    s = result["summary"]
    print(f"{s['points_changed']} of {s['points3D']} 3D points changed, {s['points_unchanged']} unchanged, "
          f"{s['points_unknown']} unknown ({s['points_with_votes']} with votes); {s['significant_images']} of "
          f"{s['map_images']} map images significantly changed (>= {100 * result['significant_fraction']:g} % of "
          "their 3D-backed features)")
    if args.list == "images":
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


def cmd_localize(args) -> int:
    from colmap_cd.tools.localize import LocalizeOptions, localize
    c = localize(args.model, args.database, args.images, args.intrinsics, args.out,
                 LocalizeOptions(**given_options(args), progress=not args.quiet))
    print(f"localized {c['localized']} of {c['queries']} queries ({c['failed']} failed), median "
          f"{c['median_inliers']:.0f} inliers; poses {c['poses']}, log {c['log']}")
    return 0


def cmd_evaluate_localization(args) -> int:
    from colmap_cd.tools.localize import evaluate_localization
    names = None
    if args.names:
        names = {line.split()[0] for line in Path(args.names).read_text().splitlines()
                 if line.strip() and not line.startswith("#")}
    r = evaluate_localization(args.poses, args.gt, names)
    if args.json:
        print(json.dumps(r, indent=1))
        return 0
    print(f"{r['localized']} of {r['queries']} queries localized")
    print("| queries | median inliers | median error (m) | 0-1 m | 1-3 m | > 3 m | median rotation (deg) | s/query |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {r['queries']} | {r['median_inliers']:.0f} | {r['median_error_m']:.3f} | {100 * r['within_1m']:.1f} % | "
          f"{100 * r['within_1_3m']:.1f} % | {100 * r['beyond_3m']:.1f} % | {r['median_rotation_deg']:.3f} | "
          f"{r['seconds_per_query']:.2f} |")
    return 0


def cmd_run(args) -> int:
    from colmap_cd.tools.run import BatchOptions, run_batch
    result = run_batch(_workspace(args), BatchOptions(
        images=args.images, poses=args.poses, intrinsics=args.intrinsics, batch=args.batch, config=args.config,
        semantics=args.semantics, export=args.export, remap=args.remap, overwrite=args.overwrite,
        num_workers=args.num_workers, executor=args.executor, scheduler=args.scheduler, progress=not args.quiet))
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


def cmd_runs(args) -> int:
    from colmap_cd.colmap.workspace import open_workspace
    store, _ = open_workspace(_workspace(args), readonly=True, full_model=False)
    try:
        runs = store.runs()
    finally:
        store.close()
    if args.json:
        print(json.dumps(runs, indent=1))
        return 0
    print("| run | stage | status | started | finished | options |\n|---|---|---|---|---|---|")
    for r in runs:
        print(f"| {r['run_id']} | {r['stage']} | {r['status']} | {r['started_at']} | {r['finished_at'] or ''} | "
              f"{json.dumps(r['options'], sort_keys=True)} |")
    return 0


def cmd_release(args) -> int:
    from colmap_cd.tools import releases
    options = releases.ReleaseOptions(**given_options(args), progress=not args.quiet)
    c = releases.main(_workspace(args), options)
    folder = releases.current_folder(_workspace(args))
    if c.get("nothing_changed"):
        print(f"the map has not changed since version {c['current']}: no new version ({folder})")
        return 0
    print(f"version {c['version']} (from {c['parent']}): {c['points3D_removed']} 3D points removed, "
          f"{c['points3D_added']} added, {c['images_added']} images added, {c['significantly_changed_map_images']} "
          f"map images significantly changed; {c['stored_bytes']:,} bytes stored; {folder}")
    return 0


def cmd_versions(args) -> int:
    from colmap_cd.tools import releases
    rows = releases.versions(_workspace(args))
    if args.json:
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


def cmd_diff(args) -> int:
    from colmap_cd.tools import releases
    d = releases.diff(_workspace(args), args.a, args.b)
    if args.json:
        print(json.dumps(d, indent=1))
        return 0
    print(f"from version {args.a} to {args.b}:")
    for what in ("points3D", "images"):
        print(f"  {what:<9} {len(d[what]['removed'])} removed, {len(d[what]['added'])} added, "
              f"{len(d[what]['changed'])} changed")
    return 0


def cmd_checkout(args) -> int:
    from colmap_cd.tools import releases
    release = releases.checkout(_workspace(args), args.version, args.out, args.overwrite)
    counts = release.manifest["counts"] if release is not None else None
    what = (f"{counts['images']} images, {counts['points3D']} 3D points, checksums as released" if counts
            else "the workspace's own model")
    print(f"{args.out}: map version {args.version} ({what})")
    return 0


def cmd_rollback(args) -> int:
    from colmap_cd.tools import releases
    withdrawn = releases.rollback(_workspace(args), args.version)
    print(f"map version {args.version} is current again; withdrawn: "
          f"{', '.join(map(str, withdrawn)) or 'none'} (kept: 'colmap-cd versions' lists them)")
    return 0


def cmd_watch(args) -> int:
    from colmap_cd.tools.watch import WatchOptions, watch
    options = WatchOptions(once=args.once, interval_s=args.interval, config=args.config, semantics=args.semantics,
                           release_every=args.release_every, release_when_changed=args.release_when_changed,
                           num_workers=args.num_workers, progress=not args.quiet)
    watch(_workspace(args), args.inbox, options, report=lambda line: print(line, flush=True))
    return 0


def cmd_evaluate_masks(args) -> int:
    from colmap_cd.tools.evaluate import evaluate_masks, ground_truth
    gt = ground_truth(args.gt).masks
    if gt is None:
        raise InputError(f"{args.gt}: no change masks there (change_masks/ or *.png)")
    result = evaluate_masks(_workspace(args), gt, args.side, args.masks, args.region, args.per)
    if args.json:
        print(json.dumps(result.as_dict(), indent=1))
        return 0
    unit = "pairs" if result.masks == "pair" else "map images"
    print(f"{result.side}-side {result.masks} masks: {result.num_masks} masks of {result.num_images} images, "
          f"{result.region} region, pooled per {result.per}")
    print("| | fwIOU | mIOU | F1 | precision | recall |\n|---|---|---|---|---|---|")
    for label, sc in (("pooled", result.pooled), (f"mean over {unit}", result.mean)):
        print(f"| {label} | {sc['fwIOU']:.3f} | {sc['mIOU']:.3f} | {sc['F1']:.3f} | "
              f"{sc['precision']:.3f} | {sc['recall']:.3f} |")
    return 0


def cmd_evaluate_points(args) -> int:
    from colmap_cd.tools.evaluate import POINT_SOURCES, evaluate_points, ground_truth
    gt = ground_truth(args.gt).points
    if gt is None:
        raise InputError(f"{args.gt}: no points3D_state.txt there")
    result = evaluate_points(_workspace(args), gt)
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"changed 3D points: {result['points_changed_truth']} of {result['points_scored']} scored points "
          f"are truly changed ({result['nuisance_left_out']} nuisance points left out)")
    print("| source | predicted | precision | recall | F1 |\n|---|---|---|---|---|")
    for source in (*POINT_SOURCES, "all"):
        sc = result[source]
        print(f"| {source} | {sc['predicted']} | {sc['precision']:.3f} | {sc['recall']:.3f} | {sc['F1']:.3f} |")
    return 0


def cmd_demo(args) -> int:
    from colmap_cd.tools.demo import run_demo
    result = run_demo(args.output, num_workers=args.num_workers, progress=not args.quiet)
    m, s = result["metrics"], result["batch"]["summary"]
    points = m["changed_points"]
    print(f"demo: {s['queries']} queries, {s['aligned']} of {s['pairs']} pairs aligned, {s['master_masks']} master "
          f"masks, {s['points_changed']} changed 3D points "
          f"({s['points_changed_direct']} in master masks), {s['significant_images']} significantly changed map images")
    print(f"change masks F1: pairs (map side) {m['pair_masks_map_F1']:.3f}, master masks {m['master_masks_F1']:.3f}; "
          f"changed 3D points precision {points['precision']:.3f}, recall {points['recall']:.3f}")
    print("| map | localised | median inliers | median error (m) |\n|---|---|---|---|")
    for label, r in result["localization"].items():
        print(f"| {label} | {r['localized']}/{r['queries']} | {r['median_inliers']:.0f} | {r['median_error_m']:.3f} |")
    print(f"report: {result['report']}  ({result['seconds']:.0f} s)")
    return 0


def cmd_synth(args) -> int:
    from colmap_cd.tools.synth.build import SynthOptions, build_dataset
    started = time.time()
    summary = build_dataset(args.output, SynthOptions(
        seed=args.seed, size=args.size, preset=args.preset, map_k1=args.map_k1, rebuilt=args.rebuilt,
        batches=args.batches, num_workers=args.num_workers,
        overwrite=args.overwrite, progress=not args.quiet))
    print(f"{args.output}: {summary['num_map_images']} map images, {summary['num_queries']} queries, "
          f"{summary['num_points3D']} 3D points ({summary['points3D_state_counts']['changed']} changed), "
          f"median {summary['median_verified_matches_per_map_pair']:.0f} verified matches per map pair, "
          f"{time.time() - started:.1f} s")
    return 0


def _add_workers_arg(p: argparse.ArgumentParser):
    p.add_argument("--workers", dest="num_workers", type=int, default=0,
                   help="worker processes on this machine (default: 0, every core)")


def _kernel_options(args):
    """compare's options of the detect kernel: compare's defaults < the flags given."""
    from colmap_cd.tools.compare import compare_options
    return compare_options(**given_options(args), progress=not args.quiet)


def build_parser() -> argparse.ArgumentParser:
    from colmap_cd.kernel.alignment import AlignOptions
    from colmap_cd.kernel.pair_inputs import DetectOptions
    from colmap_cd.stages.evidence import SIGNIFICANT_FRACTION
    from colmap_cd.tools.compare import ALIGN_MODES, COMPARE_DEFAULTS
    from colmap_cd.tools.localize import LocalizeOptions
    parser = Parser(prog="colmap-cd", description=__doc__.split("\n\n")[0].split(": ", 1)[1],
                    epilog="Each command's own flags: colmap-cd COMMAND --help. Exit status: 0 done, 1 the "
                           "workspace cannot be written, 2 bad input or a missing earlier stage, 130 interrupted.")
    parser.add_argument("--version", action="version", version=f"colmap_cd {__version__}")
    common = Parser(add_help=False)
    common.add_argument("--quiet", action="store_true", help="no progress bars or info messages")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=Parser)

    # In the order a user meets them: set up, the pipeline (registry order), results, tools.
    p = sub.add_parser("init", parents=[common], help="validate a COLMAP workspace and create the cd_ tables")
    _add_workspace_args(p)
    p.add_argument("--extraction-options", type=Path, metavar="FILE.json",
                   help="the SIFT options the map was extracted with, as JSON (default: COLMAP's defaults)")
    p.add_argument("--upgrade", action="store_true",
                   help="upgrade a database from before COLMAP 3.12 (rigs and frames) first, keeping a backup")
    p.set_defaults(func=cmd_init, parser=p)

    p = sub.add_parser("queries", help="manage query batches (queries add)")
    qsub = p.add_subparsers(dest="queries_command", required=True, metavar="add", parser_class=Parser)
    p = qsub.add_parser("add", parents=[common], help="ingest a batch of query images with their VPS poses")
    _add_workspace_args(p)
    p.add_argument("--images", type=Path, required=True, metavar="DIR", help="folder the query names are relative to")
    p.add_argument("--poses", type=Path, required=True,
                   help="poses file 'name qw qx qy qz tx ty tz' (cam_from_world, hloc's format) or a COLMAP "
                        "model folder")
    p.add_argument("--intrinsics", type=Path, help="queries_with_intrinsics.txt (name MODEL W H params...)")
    p.add_argument("--batch", help="batch name (default: a UTC timestamp)")
    p.add_argument("--num-threads", type=int, default=-1,
                   help="SIFT extraction threads (default: -1, every core)")
    p.set_defaults(func=cmd_queries_add, parser=p)

    p = sub.add_parser("run", parents=[common], help="initialise if needed, ingest a batch and run every stage on it")
    _add_workspace_args(p)
    p.add_argument("--images", type=Path, required=True, metavar="DIR", help="folder the query names are relative to")
    p.add_argument("--poses", type=Path, required=True, help="VPS poses (hloc's format) or a COLMAP model folder")
    p.add_argument("--intrinsics", type=Path, help="queries_with_intrinsics.txt")
    p.add_argument("--batch", help="batch name (default: a UTC timestamp)")
    p.add_argument("--semantics", metavar="BACKEND",
                   help="detect's semantic backend: none, geometry, labels:DIR or torchscript:PATH (default: none)")
    p.add_argument("--config", type=Path, metavar="FILE.toml",
                   help="stage options, a table per stage with the flags as keys: [align] min-inliers = 80")
    p.add_argument("--export", type=Path, metavar="OUT", help="also export the filtered model to this folder")
    p.add_argument("--remap", type=Path, metavar="OUT", help="also re-map the changed areas into this model folder")
    p.add_argument("--overwrite", action="store_true", help="replace existing --export and --remap folders")
    _add_workers_arg(p)
    p.add_argument("--executor", choices=("local", "dask"), default="local",
                   help="where the parallel stages' work units run (default: local)")
    p.add_argument("--scheduler", default="", metavar="tcp://HOST:8786",
                   help="with --executor dask: the scheduler's address")
    p.set_defaults(func=cmd_run, parser=p)

    for spec in registry.STAGES:
        _add_stage_parser(sub, spec, common)

    p = sub.add_parser("changes", parents=[common], help="3D point states and significantly changed map images")
    _add_workspace_args(p)
    p.add_argument("--format", choices=["text", "csv", "json"], default="text",
                   help="text (a table), csv (one row per image or point) or json (both lists) (default: text)")
    p.add_argument("--list", choices=["images", "points"], default="images",
                   help="what text and csv list (default: images)")
    p.add_argument("--state", choices=["changed", "unchanged", "unknown", "all"], default="changed",
                   help="the 3D points listed, by state (default: changed)")
    p.add_argument("--significant", type=float, default=SIGNIFICANT_FRACTION,
                   help="share of an image's 3D-backed features that makes it significantly changed "
                        f"(default: {SIGNIFICANT_FRACTION:g})")
    p.set_defaults(func=cmd_changes, parser=p)

    p = sub.add_parser("status", parents=[common], help="counts of map and query images and of the cd_ tables")
    _add_workspace_args(p)
    p.set_defaults(func=cmd_status, parser=p)

    p = sub.add_parser("runs", parents=[common], help="the recorded runs and the options each ran with")
    _add_workspace_args(p)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_runs, parser=p)

    p = sub.add_parser("watch", parents=[common], help="process the batches dropped in an inbox as they arrive "
                                                       "(run on each, releases as asked)")
    _add_workspace_args(p)
    p.add_argument("inbox", type=Path, metavar="INBOX",
                   help="folder of batches: INBOX/NAME/{images/, poses.txt, intrinsics.txt}, complete once "
                        "INBOX/NAME/READY exists")
    p.add_argument("--once", action="store_true", help="process the ready batches and exit (for cron)")
    p.add_argument("--interval", type=float, default=10.0, metavar="SECONDS",
                   help="seconds between looks at the inbox (default: 10)")
    p.add_argument("--config", type=Path, metavar="FILE.toml", help="run's options, a table per stage")
    p.add_argument("--semantics", metavar="BACKEND", help="detect's semantics for every batch")
    p.add_argument("--release-every", type=int, default=0, metavar="N",
                   help="release a map version after every N batches (default: 0, not by count)")
    p.add_argument("--release-when-changed", type=float, default=0.0, metavar="FRACTION",
                   help="release when this share of the map's 3D points would change against the current "
                        "version (default: 0, off)")
    _add_workers_arg(p)
    p.set_defaults(func=cmd_watch, parser=p)

    from colmap_cd.tools.releases import ReleaseOptions
    p = sub.add_parser("release", parents=[common],
                       help="the next version of the map: the filtered model (re-mapped with --remap), its manifest "
                            "and changelog, in WS/releases/current")
    _add_workspace_args(p)
    add_options(p, ReleaseOptions, skip=EXECUTOR_FIELDS)
    p.set_defaults(func=cmd_release, parser=p)

    p = sub.add_parser("versions", parents=[common], help="the map's versions, the current one marked")
    _add_workspace_args(p)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_versions, parser=p)

    p = sub.add_parser("diff", parents=[common], help="3D points and images removed, added and changed between "
                                                      "two map versions")
    _add_workspace_args(p)
    p.add_argument("a", type=int, metavar="A", help="a version (0: the workspace's model)")
    p.add_argument("b", type=int, metavar="B", help="another version")
    p.add_argument("--json", action="store_true", help="print the ids and image names as JSON")
    p.set_defaults(func=cmd_diff, parser=p)

    p = sub.add_parser("checkout", parents=[common], help="write a map version as a COLMAP model, as released")
    _add_workspace_args(p)
    p.add_argument("version", type=int, metavar="VERSION", help="the version (0: the workspace's model)")
    p.add_argument("out", type=Path, metavar="OUT", help="model folder to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    p.set_defaults(func=cmd_checkout, parser=p)

    p = sub.add_parser("rollback", parents=[common], help="make an earlier map version current again (the later "
                                                          "ones are kept, withdrawn)")
    _add_workspace_args(p)
    p.add_argument("version", type=int, metavar="VERSION", help="the version to serve again (0: the workspace's model)")
    p.set_defaults(func=cmd_rollback, parser=p)

    p = sub.add_parser("report", parents=[common], help="a static HTML report of the workspace")
    _add_workspace_args(p)
    p.add_argument("--out", type=Path, required=True, help="report folder (index.html and its images)")
    p.add_argument("--gt", type=Path, metavar="DIR",
                   help="ground truth: synth's gt/ folder (change_masks/, points3D_state.txt), its change_masks/ "
                        "folder, or a points3D_state.txt file")
    p.add_argument("--localization", action="append", metavar="LABEL=RESULTS",
                   help="a 'colmap-cd localize' results file to tabulate (repeatable)")
    p.add_argument("--localization-gt", type=Path, help="true poses of the localised images")
    p.add_argument("--per-page", type=_positive_int, default=25, help="pairs or master masks per page (default: 25)")
    p.add_argument("--thumb-width", type=_positive_int, default=240, help="thumbnail width, px (default: 240)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report folder")
    _add_workers_arg(p)
    p.set_defaults(func=cmd_report, parser=p)

    p = sub.add_parser("evaluate", help="evaluate results against ground truth (masks, points, localization)")
    esub = p.add_subparsers(dest="evaluate_command", required=True, metavar="WHAT", parser_class=Parser)
    p = esub.add_parser("masks", parents=[common], help="fwIOU, mIOU, F1 of pair or master change masks")
    _add_workspace_args(p)
    p.add_argument("--gt", type=Path, required=True, metavar="DIR",
                   help="ground truth: synth's gt/ folder, or its change_masks/ folder (<image name>.png)")
    p.add_argument("--side", choices=["map", "query"], default="map",
                   help="which image of each pair is scored (default: map)")
    p.add_argument("--masks", choices=["pair", "master"], default="pair", help="which masks (default: pair)")
    p.add_argument("--region", choices=["common", "full"], default="common",
                   help="pixels scored: the pairs' common area, or every pixel (default: common)")
    p.add_argument("--per", choices=["pair", "image"], default="pair",
                   help="pool every mask (pair) or weigh every image once (image) (default: pair)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_evaluate_masks, parser=p)
    p = esub.add_parser("points", parents=[common], help="precision, recall, F1 of the changed 3D points")
    _add_workspace_args(p)
    p.add_argument("--gt", type=Path, required=True, metavar="PATH",
                   help="ground truth: synth's gt/ folder, or a points3D_state.txt file (point3D_id state ...)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_evaluate_points, parser=p)
    p = esub.add_parser("localization", parents=[common], help="the paper's localisation table")
    p.add_argument("--poses", type=Path, required=True, help="poses written by 'colmap-cd localize'")
    p.add_argument("--gt", type=Path, required=True, help="true poses, hloc's format (cam_from_world)")
    p.add_argument("--names", type=Path, help="only these queries (one name per line)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_evaluate_localization, parser=p)

    p = sub.add_parser("localize", parents=[common], help="localise query images against a COLMAP model")
    p.add_argument("--model", type=Path, required=True, help="COLMAP model to localise against (e.g. a filtered one)")
    p.add_argument("--database", type=Path, required=True, help="the workspace's database.db (features, descriptors)")
    p.add_argument("--images", type=Path, required=True, metavar="DIR", help="folder the query names are relative to")
    p.add_argument("--intrinsics", type=Path, required=True, help="queries_with_intrinsics.txt")
    p.add_argument("--out", type=Path, required=True, help="poses file to write (hloc's format); the log goes "
                   "beside it")
    add_options(p, LocalizeOptions, skip=EXECUTOR_FIELDS[1:])
    p.set_defaults(func=cmd_localize, parser=p)

    p = sub.add_parser("compare", parents=[common],
                       help="change mask of one photo against another of the same place (no workspace)")
    p.add_argument("image_a", type=Path, metavar="A", help="the image whose change mask is written")
    p.add_argument("image_b", type=Path, metavar="B", help="the other image")
    p.add_argument("--out", type=Path, required=True, help="change mask of A (.png, 255 = changed)")
    p.add_argument("--align", choices=ALIGN_MODES, default="auto",
                   help="homography between the images (QMALIGN's 5-DOF/8-DOF, auto: the better), or identity for "
                        "pairs aligned already (default: auto)")
    p.add_argument("--min-inliers", type=int, default=AlignOptions.min_inliers,
                   help=f"alignment inliers needed (default: {AlignOptions.min_inliers})")
    p.add_argument("--overlay", type=Path, help="also write A blended with B warped, changes in red")
    p.add_argument("--gt", type=Path, metavar="MASK.png", help="a ground-truth mask of A: print F1, precision, recall")
    add_options(p, DetectOptions, skip=NEEDS_MAP + EXECUTOR_FIELDS + ("batch_size",),
                defaults=COMPARE_DEFAULTS,
                title="change detection (the detect kernel)")
    p.set_defaults(func=cmd_compare, parser=p)

    p = sub.add_parser("demo", parents=[common], help="the whole mission on the sample street, with its report")
    p.add_argument("output", type=Path, nargs="?", default=Path("sample_reconstructions/street_small"), metavar="DIR",
                   help="the sample street's folder, built when missing (default: %(default)s)")
    _add_workers_arg(p)
    p.set_defaults(func=cmd_demo, parser=p)

    p = sub.add_parser("synth", parents=[common], help="build the synthetic street sample with its ground truth")
    p.add_argument("output", type=Path, metavar="DIR", help="folder to build it in")
    p.add_argument("--seed", type=int, default=0, help="random seed of the scene, its changes and queries (default: 0)")
    p.add_argument("--size", choices=["small", "medium"], default="small", help="street length (default: small)")
    p.add_argument("--preset", choices=["default", "hard"], default="default",
                   help="hard: cast shadows that move between t0 and t1, a harsher light, each query's own "
                        "phone camera, exposure, white balance, motion blur and JPEG quality, and a "
                        "SIMPLE_RADIAL map camera (k1 -0.08) (default: default)")
    p.add_argument("--rebuilt", choices=["facade", "modern"], default="facade",
                   help="how the rebuilt facade is rebuilt: facade (a new front of the same kind, floors where "
                        "they were) or modern (glass and panels, nothing where it was) (default: facade)")
    p.add_argument("--map-k1", type=float,
                   help="radial distortion of the map camera: SIMPLE_RADIAL with this k1 (e.g. -0.12, "
                        "barrel); 0 keeps SIMPLE_PINHOLE (default: 0, or -0.08 with --preset hard). "
                        "Queries stay pinhole")
    p.add_argument("--batches", type=int, default=0, metavar="N",
                   help="the queries arrive in N batches (batches/001 ..., each a watch inbox batch) while the "
                        "changes happen: some from the first batch, some later, one undone; gt/batches/NNN/ has "
                        "each batch's points3D_state.txt (default: 0, one queries/ batch after every change)")
    _add_workers_arg(p)
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.set_defaults(func=cmd_synth, parser=p)
    return parser


# The errors of a workspace that cannot take more writes: a full disk or quota, a read-only
# filesystem, no permission.
STORAGE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM}
SQLITE_STORAGE_ERRORS = ("database or disk is full", "attempt to write a readonly database", "disk I/O error")


def _storage_error(e: Exception, args) -> str | None:
    """The one-line message of a storage error, None for other errors."""
    if isinstance(e, OSError) and e.errno in STORAGE_ERRNOS:
        where = e.filename or getattr(args, "workspace", "")
        reason = e.strerror
    elif isinstance(e, sqlite3.OperationalError) and any(m in str(e) for m in SQLITE_STORAGE_ERRORS):
        where = getattr(args, "database", None) or Path(getattr(args, "workspace", "")) / "database.db"
        reason = str(e)
    else:
        return None
    return (f"{where}: {reason}; the database keeps what was committed before (each batch of results is "
            "one transaction): free space or make the workspace writable, and run again")


def _parse(parser: argparse.ArgumentParser, argv):
    """Parse; an unknown flag is reported by the command it was given to, with its usage (and
    the new name of a renamed flag)."""
    args, extra = parser.parse_known_args(argv)
    if extra:
        command = getattr(args, "parser", parser)
        renamed = [f"{flag} is now {RENAMED_FLAGS[flag]}" for flag in (e.split("=")[0] for e in extra)
                   if flag in RENAMED_FLAGS]
        command.error("; ".join(renamed) if renamed else f"unrecognized arguments: {' '.join(extra)}")
    return args


def _quiet_closed_pipe() -> int:
    """The reader of our output went away (``| head``): no traceback, and no second error when
    Python flushes stdout at exit."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return EXIT_CLOSED_PIPE


def main(argv=None) -> int:
    parser = build_parser()
    args = _parse(parser, argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(levelname)s: %(message)s")
    # COLMAP's own INFO/WARNING log lines are progress chatter here; errors still show.
    import pycolmap
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    try:
        status = args.func(args)
        sys.stdout.flush()  # a closed pipe shows here, not at exit, where it would be a traceback
        return status
    except InputError as e:
        print(f"colmap-cd: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except (OSError, sqlite3.OperationalError) as e:
        if isinstance(e, BrokenPipeError):
            return _quiet_closed_pipe()
        message = _storage_error(e, args)
        if message is None:
            raise
        print(f"colmap-cd: error: {message}", file=sys.stderr)
        return EXIT_STORAGE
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
