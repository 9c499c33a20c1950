"""``colmap-cd``: the command-line tools, a thin layer over the stage functions.

Bad input ends with one line ``colmap-cd: error: ...`` on stderr and exit status 2, like
argparse's own usage errors.
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import sqlite3
import sys
import time
from pathlib import Path

from . import __version__
from .errors import InputError

log = logging.getLogger("colmap_cd")


def _workspace(args):
    from .workspace import Workspace
    return Workspace.at(args.workspace, args.database, args.image_path, args.sparse)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _add_workspace_args(p: argparse.ArgumentParser):
    p.add_argument("workspace", type=Path, help="COLMAP workspace folder")
    p.add_argument("--database", type=Path, help="database path (default WS/database.db)")
    p.add_argument("--image-path", type=Path, help="map image folder (default WS/images)")
    p.add_argument("--sparse", type=Path, help="map model folder (default WS/sparse/0)")


def cmd_init(args) -> int:
    from .workspace import init_workspace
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
        if not agreement["agree"]:
            log.warning("the queries' features will differ from the map's (other extraction options or another "
                        "SIFT): pass the options the map was extracted with (--extraction-options FILE), or expect "
                        "fewer query-map matches")
    verb = {"created": "created", "migrated": "migrated", "current": "already initialised:"}[summary["schema"]]
    print(f"{args.workspace}: {verb} cd_ schema version {summary['schema_version']}; "
          f"{summary['map_images']} map images, {summary['points3D']} 3D points")
    return 0


def cmd_queries_add(args) -> int:
    from .queries import QueryBatchOptions, add_queries
    result = add_queries(_workspace(args), QueryBatchOptions(
        images=args.images, poses=args.poses, intrinsics=args.intrinsics, batch=args.batch,
        num_threads=args.num_threads, progress=not args.quiet))
    print(f"batch {result.batch}: added {len(result.added)} queries, skipped {len(result.skipped)} "
          "already ingested")
    for name in result.skipped:
        log.info("skipped (already ingested): %s", name)
    return 0


def cmd_status(args) -> int:
    from .workspace import open_workspace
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


def cmd_pairs(args) -> int:
    from .pairs import PairOptions, main as select
    counts = select(_workspace(args), PairOptions(max_distance_m=args.max_distance, max_angle_rad=args.max_angle,
                                                  batch=args.batch, progress=not args.quiet))
    print(f"{counts['pairs_found']} pairs within {args.max_distance:g} m and {args.max_angle:g} rad "
          f"({counts['queries_with_pairs']} of {counts['queries']} queries), {counts['pairs_added']} new")
    return 0


def cmd_align(args) -> int:
    from .align import AlignOptions, main as align
    counts = align(_workspace(args), AlignOptions(
        model=args.model, min_inliers=args.min_inliers, ratio=args.ratio, max_error_px=args.max_error,
        **_executor(args), progress=not args.quiet))
    print(f"aligned {counts['aligned']}, rejected {counts['rejected']} of {counts['pairs']} pairs to do")
    return 0


def cmd_detect(args) -> int:
    from .detect import main as detect
    counts = detect(_workspace(args), _kernel_options(args, batch_size=args.batch_size, **_executor(args),
                                                      progress=not args.quiet))
    print(f"detected changes in {counts['detected']} of {counts['pairs']} aligned pairs to do")
    return 0


def cmd_compare(args) -> int:
    import cv2

    from .align import AlignOptions
    from .compare import compare_images, overlay, read_image, write_image_atomically
    from .metrics import confusion, scores
    from .segmentation.semantic import semantic_backend
    from .segmentation.visual import segment_backend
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
          f" of {result.num_keypoints[0]}, B {result.num_changed[1]}/{result.num_unchanged[1]} of {result.num_keypoints[1]})")
    if gt is not None:
        s = scores(confusion(gt, result.mask))
        print(f"against {args.gt}: F1 {s['F1']:.3f}, precision {s['precision']:.3f}, recall {s['recall']:.3f}")
    return 0


def cmd_report(args) -> int:
    from .report import ReportOptions, parse_localization, write_report
    localization = parse_localization(args.localization, args.localization_gt)
    result = write_report(_workspace(args), ReportOptions(
        out=args.out, gt=args.gt, localization=localization, localization_gt=args.localization_gt,
        per_page=args.per_page, thumb_width=args.thumb_width, overwrite=args.overwrite,
        num_workers=args.num_workers, progress=not args.quiet))
    print(f"report: {result['index']} ({result['pairs']} pairs, {result['masters']} master masks, "
          f"{result['pages']} pages)")
    return 0


def cmd_aggregate(args) -> int:
    from .aggregate import AggregateOptions, main as aggregate
    counts = aggregate(_workspace(args), AggregateOptions(
        min_pairs=args.min_pairs, threshold=args.threshold, min_coverage=args.min_coverage,
        mean_queries=not args.no_mean_queries, **_executor(args), progress=not args.quiet))
    print(f"{counts['master_masks']} master masks ({counts['map_images']} map images to do, "
          f"{counts['images_below_min_pairs']} with fewer than {args.min_pairs} detected pairs), "
          f"{counts['observations_changed']} observations marked changed")
    return 0


def cmd_describe(args) -> int:
    from .retrieval import DescribeOptions, main as describe
    counts = describe(_workspace(args), DescribeOptions(
        backend=args.global_backend, clusters=args.clusters, pca_dim=args.pca_dim, batch_size=args.batch_size,
        **_executor(args), progress=not args.quiet))
    print(f"described {counts['described']} of {counts['map_images']} map images ({counts['backend']})")
    return 0


def cmd_propagate(args) -> int:
    from .propagate import PropagateOptions, main as propagate
    counts = propagate(_workspace(args), PropagateOptions(
        min_similarity=args.min_similarity, max_angle_rad=args.max_angle, radius_m=args.radius,
        min_changed_fraction=args.min_changed_fraction, indirect=not args.no_indirect, rule=args.rule,
        progress=not args.quiet))
    if counts.get("skipped"):
        print("nothing changed since the last propagation")
        return 0
    print(f"{counts['points_changed']} changed 3D points ({counts['points_changed_direct']} direct, "
          f"{counts['points_changed_indirect']} indirect) of {counts['points_with_votes']} with votes; "
          f"{counts['observations_direct']} direct and {counts['observations_indirect']} indirect observations "
          f"from {counts['master_images']} master images")
    return 0


def cmd_changes(args) -> int:
    import csv
    from .propagate import summarise_changes
    result = summarise_changes(_workspace(args), args.significant)
    if result["stale"]:
        log.warning("master masks or descriptors changed since the last propagation: run 'colmap-cd propagate'")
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
    print(f"{s['points_changed']} of {s['points3D']} 3D points changed ({s['points_changed_direct']} direct, "
          f"{s['points_changed_indirect']} indirect); {s['significant_images']} of {s['map_images']} map images "
          f"significantly changed (>= {100 * result['significant_fraction']:g} % of their 3D-backed features)")
    if args.list == "images":
        print("| image | 3D features | changed direct | changed indirect | fraction |\n|---|---|---|---|---|")
        for r in rows:
            if r["significant"]:
                print(f"| {r['name']} | {r['features_3d']} | {r['changed_direct']} | {r['changed_indirect']} | "
                      f"{r['fraction']:.3f} |")
    else:
        print("| point3D_id | x | y | z | source | votes |\n|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['point3D_id']} | {r['x']:.2f} | {r['y']:.2f} | {r['z']:.2f} | {r['source']} | "
                  f"{r['votes_changed']}/{r['votes_total']} |")
    return 0


def cmd_export(args) -> int:
    from .update import ExportOptions, main as export
    c = export(_workspace(args), ExportOptions(output=str(args.output), include=args.include,
                                               overwrite=args.overwrite, text=args.text, progress=not args.quiet))
    print(f"{args.output}: {c['points3D_after']} 3D points ({c['points3D_removed']} removed), "
          f"{c['observations_after']} observations ({c['observations_removed']} removed: "
          f"{c['observations_marked']} marked {c['include']}, the rest on deleted points)")
    return 0


def cmd_localize(args) -> int:
    from .localize import LocalizeOptions, localize
    c = localize(args.model, args.database, args.images, args.intrinsics, args.out, LocalizeOptions(
        top_k=args.top_k, ratio=args.ratio, max_error_px=args.max_error, min_inliers=args.min_inliers,
        global_backend=args.global_backend, num_workers=args.num_workers, progress=not args.quiet))
    print(f"localized {c['localized']} of {c['queries']} queries ({c['failed']} failed), median "
          f"{c['median_inliers']:.0f} inliers; poses {c['poses']}, log {c['log']}")
    return 0


def cmd_evaluate_localization(args) -> int:
    from .localize import evaluate_localization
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


def cmd_remap(args) -> int:
    from .remap import RemapOptions, main as remap
    c = remap(_workspace(args), RemapOptions(
        output=str(args.out), images=str(args.images) if args.images else None, icp=args.icp,
        overwrite=args.overwrite, progress=not args.quiet))
    print(f"{args.out}: {c['new_images']} query images of {c['sites']} sites ({c['area_queries']} in the changed area of "
          f"{c['changed_map_images']} map images) merged with {c['new_points3D']} new 3D points, "
          f"{c['map_points_tied']} map points tied; camera centres {c['median_centre_error_to_vps_after_ba_m']:.3f} m "
          f"from their VPS positions (median); {c['sub_models_dropped']} sub-models dropped")
    return 0


def cmd_run(args) -> int:
    from .run import BatchOptions, run_batch
    result = run_batch(_workspace(args), BatchOptions(
        images=args.images, poses=args.poses, intrinsics=args.intrinsics, batch=args.batch, config=args.config,
        semantics=args.semantics, export=args.export, remap=args.remap, **_executor(args),
        progress=not args.quiet))
    s = result["summary"]
    print(f"batch {result['batch']}: {s['queries']} queries, {s['pairs']} pairs, {s['aligned']} aligned, "
          f"{s['masks']} with masks, {s['master_masks']} master masks, changed points {s['points_changed_direct']} "
          f"direct / {s['points_changed_indirect']} indirect, {s['significant_images']} significantly changed images")
    print("| stage | did | seconds |\n|---|---|---|")
    for stage, (counts, seconds) in result["stages"].items():
        did = "skipped (nothing changed)" if counts == {"skipped": True} else ", ".join(
            f"{k} {v}" for k, v in counts.items() if isinstance(v, (int, float)) and not isinstance(v, bool))
        print(f"| {stage} | {did} | {seconds:.1f} |")
    return 0


def cmd_runs(args) -> int:
    from .workspace import open_workspace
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


def cmd_evaluate_masks(args) -> int:
    from .evaluate import evaluate_masks
    result = evaluate_masks(_workspace(args), args.gt, args.side, args.masks, args.region, args.per)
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
    from .evaluate import evaluate_points
    result = evaluate_points(_workspace(args), args.gt)
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"changed 3D points: {result['points_changed_truth']} of {result['points_scored']} scored points "
          f"are truly changed ({result['nuisance_left_out']} nuisance points left out)")
    print("| source | predicted | precision | recall | F1 |\n|---|---|---|---|---|")
    for source in ("direct", "indirect", "all"):
        sc = result[source]
        print(f"| {source} | {sc['predicted']} | {sc['precision']:.3f} | {sc['recall']:.3f} | {sc['F1']:.3f} |")
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo
    result = run_demo(args.output, num_workers=args.num_workers, progress=not args.quiet)
    m, s = result["metrics"], result["batch"]["summary"]
    points = m["changed_points"]
    print(f"demo: {s['queries']} queries, {s['aligned']} of {s['pairs']} pairs aligned, {s['master_masks']} master "
          f"masks, {s['points_changed_direct']} + {s['points_changed_indirect']} changed 3D points "
          f"(direct + indirect), {s['significant_images']} significantly changed map images")
    print(f"change masks F1: pairs (map side) {m['pair_masks_map_F1']:.3f}, master masks {m['master_masks_F1']:.3f}; "
          f"changed 3D points precision {points['precision']:.3f}, recall {points['recall']:.3f}")
    print("| map | localised | median inliers | median error (m) |\n|---|---|---|---|")
    for label, r in result["localization"].items():
        print(f"| {label} | {r['localized']}/{r['queries']} | {r['median_inliers']:.0f} | {r['median_error_m']:.3f} |")
    print(f"report: {result['report']}  ({result['seconds']:.0f} s)")
    return 0


def cmd_synth(args) -> int:
    from .synth.build import SynthOptions, build_dataset
    started = time.time()
    summary = build_dataset(args.output, SynthOptions(
        seed=args.seed, size=args.size, preset=args.preset, map_k1=args.map_k1, num_workers=args.num_workers,
        overwrite=args.overwrite, progress=not args.quiet))
    print(f"{args.output}: {summary['num_map_images']} map images, {summary['num_queries']} queries, "
          f"{summary['num_points3D']} 3D points ({summary['points3D_state_counts']['changed']} changed), "
          f"median {summary['median_verified_matches_per_map_pair']:.0f} verified matches per map pair, "
          f"{time.time() - started:.1f} s")
    return 0


def _add_workers_arg(p: argparse.ArgumentParser, executors: bool = False):
    p.add_argument("--workers", "--num-workers", dest="num_workers", type=int, default=0,
                   help="local processes (default: every core)")
    if executors:
        p.add_argument("--executor", choices=("local", "dask"), default="local",
                       help="local: a process pool here; dask: the workers of a dask.distributed cluster")
        p.add_argument("--scheduler", default="", metavar="ADDRESS",
                       help="with --executor dask: the scheduler's address (tcp://host:8786)")


def _executor(args) -> dict:
    """The executor options of a stage command."""
    return {"num_workers": args.num_workers, "executor": args.executor, "scheduler": args.scheduler}


def _add_kernel_args(p: argparse.ArgumentParser, with_3d: bool = True):
    """The QMCHANGE kernel's options, shared by detect and compare (no 3D points: no depth filter)."""
    from .compare import COMPARE_OCTAVE_SHIFT, COMPARE_SEARCH_PX
    from .detect import MATCH_TESTS, DetectOptions as D
    p.add_argument("--semantics", default=D.semantics, help="none, geometry, labels:DIR or torchscript:PATH")
    p.add_argument("--segments", default=D.segments, help="felzenszwalb, felzenszwalb-opencv, slic, none or torchscript:PATH")
    p.add_argument("--exclude", help="comma-separated ADE20K class names never counted as change "
                                     f"(default: {', '.join(D.excluded_classes)})")
    p.add_argument("--radius", type=float, default=D.radius_px, help="keypoint search radius, pixels")
    p.add_argument("--match", choices=MATCH_TESTS, default=D.match,
                   help="how a keypoint is found unchanged: its descriptor at the transferred frame in the "
                        "other image (guided), the nearest detected keypoints (detected, the paper's), or either")
    p.add_argument("--guided-quantile", type=float, default=D.guided_quantile,
                   help="guided test: unchanged when closer than this quantile of distances to unrelated positions")
    p.add_argument("--guided-search", type=float, default=D.guided_search_px if with_3d else COMPARE_SEARCH_PX,
                   help="guided test: also try 8 positions this far (px) around the transferred one; 0: off")
    p.add_argument("--guided-octave-shift", type=float,
                   default=D.guided_octave_shift if with_3d else COMPARE_OCTAVE_SHIFT,
                   help="guided test: sample descriptors in the pyramid octave of a scale this many octaves larger "
                        "than the keypoint's (0-1; larger is faster and coarser)")
    p.add_argument("--descriptor-factor", type=float, default=D.descriptor_factor,
                   help="unchanged when the descriptor distance < this x the pair's median NN distance")
    if with_3d:
        p.add_argument("--min-depth", type=float, default=D.min_depth_m,
                       help="ignore map points closer than this (m); 0: off")
    p.add_argument("--segment-ratio", type=float, default=D.segment_change_ratio,
                   help="changed share of votes that changes a segment")
    p.add_argument("--min-votes", type=_positive_int, default=D.min_segment_votes,
                   help="votes a segment needs before it can change")
    p.add_argument("--no-cross-votes", action="store_true",
                   help="only an image's own keypoints vote in its segments (not the other image's, warped)")
    p.add_argument("--no-combine", action="store_true",
                   help="each side's mask from its own segments only (not joined with the other side's, warped)")
    p.add_argument("--structure-ncc", type=float, default=D.structure_ncc,
                   help="a changed segment that correlates this much with the other image (NCC) is unchanged: "
                        "light changed, not structure; 0: off")
    if with_3d:
        p.add_argument("--no-parallax", action="store_true",
                       help="place map keypoints in the query by H only, not by projecting their 3D points "
                            "with the query's VPS pose")


def _kernel_options(args, **kw):
    from .detect import DetectOptions
    excluded = tuple(n.strip() for n in args.exclude.split(",")) if args.exclude else DetectOptions.excluded_classes
    return DetectOptions(
        semantics=args.semantics, segments=args.segments, excluded_classes=excluded, match=args.match,
        guided_quantile=args.guided_quantile, guided_search_px=args.guided_search,
        guided_octave_shift=args.guided_octave_shift, radius_px=args.radius, descriptor_factor=args.descriptor_factor,
        min_depth_m=getattr(args, "min_depth", 0.0), segment_change_ratio=args.segment_ratio, min_segment_votes=args.min_votes,
        cross_votes=not args.no_cross_votes, combine_sides=not args.no_combine, structure_ncc=args.structure_ncc,
        parallax=not getattr(args, "no_parallax", False), **kw)


def build_parser() -> argparse.ArgumentParser:
    from .aggregate import AggregateOptions
    from .align import MODELS, AlignOptions
    from .compare import ALIGN_MODES
    from .detect import DetectOptions
    from .localize import LocalizeOptions
    from .pairs import PairOptions
    from .remap import RemapOptions
    from .propagate import RULES, SIGNIFICANT_FRACTION, PropagateOptions
    from .retrieval import DescribeOptions
    parser = argparse.ArgumentParser(prog="colmap-cd", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"colmap_cd {__version__}")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--quiet", action="store_true", help="no progress bars or info messages")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("init", parents=[common], help="validate a COLMAP workspace and create the cd_ tables")
    _add_workspace_args(p)
    p.add_argument("--extraction-options", type=Path,
                   help="JSON file of the SIFT options the map was extracted with (default COLMAP's)")
    p.add_argument("--upgrade", action="store_true",
                   help="upgrade a database from before COLMAP 3.12 (rigs and frames) first, keeping a backup")
    p.set_defaults(func=cmd_init)

    p = sub.add_parser("queries", help="manage query batches")
    qsub = p.add_subparsers(dest="queries_command", required=True)
    p = qsub.add_parser("add", parents=[common], help="ingest a batch of query images with VPS poses")
    _add_workspace_args(p)
    p.add_argument("--images", type=Path, required=True, help="folder the query names are relative to")
    p.add_argument("--poses", type=Path, required=True,
                   help="poses file 'name qw qx qy qz tx ty tz' (cam_from_world) or a COLMAP model folder")
    p.add_argument("--intrinsics", type=Path, help="queries_with_intrinsics.txt (name MODEL W H params...)")
    p.add_argument("--batch", help="batch name (default: a UTC timestamp)")
    p.add_argument("--num-threads", type=int, default=-1)
    p.set_defaults(func=cmd_queries_add)

    p = sub.add_parser("status", parents=[common], help="counts of map and query images and cd_ tables")
    _add_workspace_args(p)
    p.set_defaults(func=cmd_status)

    P, A, D = PairOptions, AlignOptions, DetectOptions
    p = sub.add_parser("pairs", parents=[common], help="QMGIPS: select query-map pairs by pose")
    _add_workspace_args(p)
    p.add_argument("--max-distance", type=float, default=P.max_distance_m, help="camera centre distance, metres")
    p.add_argument("--max-angle", type=float, default=P.max_angle_rad, help="optical axis angle, radians")
    p.add_argument("--batch", help="only queries of this batch")
    p.set_defaults(func=cmd_pairs)

    p = sub.add_parser("align", parents=[common], help="QMALIGN: homography alignment of selected pairs")
    _add_workspace_args(p)
    p.add_argument("--model", choices=MODELS, default=A.model)
    p.add_argument("--min-inliers", type=int, default=A.min_inliers)
    p.add_argument("--ratio", type=float, default=A.ratio, help="Lowe's ratio test")
    p.add_argument("--max-error", type=float, default=A.max_error_px, help="homography inlier threshold, pixels")
    _add_workers_arg(p, executors=True)
    p.set_defaults(func=cmd_align)

    p = sub.add_parser("detect", parents=[common], help="QMCHANGE: change masks of aligned pairs")
    _add_workspace_args(p)
    _add_kernel_args(p)
    p.add_argument("--batch-size", type=_positive_int, default=D.batch_size, help="images per TorchScript forward pass")
    _add_workers_arg(p, executors=True)
    p.set_defaults(func=cmd_detect)

    p = sub.add_parser("demo", parents=[common], help="the whole mission on the sample street, with its report")
    p.add_argument("output", type=Path, nargs="?", default=Path("sample_reconstructions/street_small"),
                   help="the sample street's folder, built when missing (default %(default)s)")
    _add_workers_arg(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("report", parents=[common], help="a static HTML report of the workspace")
    _add_workspace_args(p)
    p.add_argument("--out", type=Path, required=True, help="report folder (index.html and its images)")
    p.add_argument("--gt", type=Path, help="ground truth: a folder with change_masks/ and/or points3D_state.txt")
    p.add_argument("--localization", action="append", metavar="LABEL=RESULTS",
                   help="a 'colmap-cd localize' results file to tabulate (repeatable)")
    p.add_argument("--localization-gt", type=Path, help="true poses of the localised images")
    p.add_argument("--per-page", type=_positive_int, default=25, help="pairs or master masks per page")
    p.add_argument("--thumb-width", type=_positive_int, default=240, help="thumbnail width, pixels")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report folder")
    _add_workers_arg(p)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("compare", parents=[common],
                       help="change mask of one photo against another of the same place (no workspace)")
    p.add_argument("image_a", type=Path, help="the image whose change mask is written")
    p.add_argument("image_b", type=Path, help="the other image")
    p.add_argument("--out", type=Path, required=True, help="change mask of IMAGE_A (.png, 255 = changed)")
    p.add_argument("--align", choices=ALIGN_MODES, default="auto",
                   help="homography between the images (QMALIGN's 5-DOF/8-DOF), or identity for aligned pairs")
    p.add_argument("--min-inliers", type=int, default=A.min_inliers, help="alignment inliers needed")
    p.add_argument("--overlay", type=Path, help="also write IMAGE_A blended with IMAGE_B warped, changes in red")
    p.add_argument("--gt", type=Path, help="a ground-truth mask of IMAGE_A: print F1, precision, recall")
    _add_kernel_args(p, with_3d=False)
    p.set_defaults(func=cmd_compare)

    G = AggregateOptions
    p = sub.add_parser("aggregate", parents=[common], help="QMPOST: master change masks and direct marking")
    _add_workspace_args(p)
    p.add_argument("--min-pairs", type=_positive_int, default=G.min_pairs,
                   help="detected pairs a map image needs for a master mask")
    p.add_argument("--threshold", type=float, default=G.threshold, help="share of the pairs' masks a pixel needs")
    p.add_argument("--min-coverage", type=float, default=G.min_coverage,
                   help="share of the pairs that must cover a pixel for their mean to count")
    p.add_argument("--no-mean-queries", action="store_true",
                   help="do not store the mean of the aligned queries (it is for the report)")
    _add_workers_arg(p, executors=True)
    p.set_defaults(func=cmd_aggregate)

    R, Q = DescribeOptions, PropagateOptions
    p = sub.add_parser("describe", parents=[common], help="global descriptors of the map images")
    _add_workspace_args(p)
    p.add_argument("--global", dest="global_backend", default=R.backend, help="vlad or torchscript:PATH")
    p.add_argument("--clusters", type=_positive_int, default=R.clusters, help="VLAD codebook size")
    p.add_argument("--pca-dim", type=_positive_int, default=R.pca_dim,
                   help="VLAD dimensions kept by the PCA-whitening (at most the map images - 1)")
    p.add_argument("--batch-size", type=_positive_int, default=R.batch_size, help="images per TorchScript forward pass")
    _add_workers_arg(p, executors=True)
    p.set_defaults(func=cmd_describe)

    p = sub.add_parser("propagate", parents=[common], help="QMPOST: indirect change and 3D point states")
    _add_workspace_args(p)
    p.add_argument("--min-similarity", type=float, default=Q.min_similarity,
                   help="global descriptor similarity (rho) a master image needs")
    p.add_argument("--max-angle", type=float, default=Q.max_angle_rad, help="optical axis angle to the master, radians")
    p.add_argument("--radius", type=float, default=Q.radius_m, help="search radius around changed points, metres")
    p.add_argument("--min-changed-fraction", type=float, default=Q.min_changed_fraction,
                   help="share of a point's observations that must be changed")
    p.add_argument("--rule", choices=RULES, default=Q.rule,
                   help="nearest: a point takes the verdict of the master's nearest judged point; "
                        "radius: changed when any changed point of the master is within the radius (the paper)")
    p.add_argument("--no-indirect", action="store_true", help="point states from the master masks' marks only")
    p.set_defaults(func=cmd_propagate)

    p = sub.add_parser("changes", parents=[common], help="changed 3D points and significantly changed map images")
    _add_workspace_args(p)
    p.add_argument("--format", choices=["text", "csv", "json"], default="text")
    p.add_argument("--list", choices=["images", "points"], default="images",
                   help="what text and csv list (json has both)")
    p.add_argument("--significant", type=float, default=SIGNIFICANT_FRACTION,
                   help="share of an image's 3D-backed features that makes it significantly changed")
    p.set_defaults(func=cmd_changes)

    p = sub.add_parser("export", parents=[common], help="a filtered COLMAP model without the changed observations")
    _add_workspace_args(p)
    p.add_argument("output", type=Path, metavar="OUT", help="model folder to write")
    p.add_argument("--include", choices=["direct", "all"], default="all",
                   help="which marked observations to remove: direct only, or direct and indirect")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    p.add_argument("--text", action="store_true", help="write a text model (.txt) instead of binary")
    p.set_defaults(func=cmd_export)

    L = LocalizeOptions
    p = sub.add_parser("localize", parents=[common], help="localise query images against a COLMAP model")
    p.add_argument("--model", type=Path, required=True, help="COLMAP model to localise against (e.g. a filtered one)")
    p.add_argument("--database", type=Path, required=True, help="the workspace's database.db (features, descriptors)")
    p.add_argument("--images", type=Path, required=True, help="folder the query names are relative to")
    p.add_argument("--intrinsics", type=Path, required=True, help="queries_with_intrinsics.txt")
    p.add_argument("--out", type=Path, required=True, help="poses file to write (hloc format); the log goes beside it")
    p.add_argument("--top-k", type=_positive_int, default=L.top_k, help="map images retrieved per query")
    p.add_argument("--ratio", type=float, default=L.ratio, help="Lowe's ratio test")
    p.add_argument("--max-error", type=float, default=L.max_error_px, help="PnP RANSAC threshold, pixels")
    p.add_argument("--min-inliers", type=int, default=L.min_inliers, help="fewer PnP inliers: the query failed")
    p.add_argument("--global", dest="global_backend", help="torchscript:PATH when the map was described with one")
    _add_workers_arg(p)
    p.set_defaults(func=cmd_localize)

    M = RemapOptions
    p = sub.add_parser("remap", parents=[common], help="re-map the changed areas by SfM and merge them into the filtered map")
    _add_workspace_args(p)
    p.add_argument("--out", type=Path, required=True, help="model folder to write")
    p.add_argument("--images", type=Path, help="folder of the query images (default: as recorded at ingestion)")
    p.add_argument("--icp", choices=["point", "plane", "none"], default=M.icp,
                   help="ICP after the Sim3 alignment (kept only when it improves the fit)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    p.set_defaults(func=cmd_remap)

    p = sub.add_parser("run", parents=[common], help="ingest a batch and run every stage on it")
    _add_workspace_args(p)
    p.add_argument("--images", type=Path, required=True, help="folder the query names are relative to")
    p.add_argument("--poses", type=Path, required=True, help="VPS poses (hloc format) or a COLMAP model folder")
    p.add_argument("--intrinsics", type=Path, help="queries_with_intrinsics.txt")
    p.add_argument("--batch", help="batch name (default: a UTC timestamp)")
    p.add_argument("--semantics", help="detect's semantic backend: none, geometry, labels:DIR or torchscript:PATH")
    p.add_argument("--config", type=Path, help="TOML file of stage options: [align] min_inliers = 80, ...")
    p.add_argument("--export", type=Path, help="also export the filtered model here")
    p.add_argument("--remap", type=Path, help="also re-map the changed areas into this model folder")
    _add_workers_arg(p, executors=True)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("runs", parents=[common], help="the recorded runs and the options each ran with")
    _add_workspace_args(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_runs)

    p = sub.add_parser("evaluate", help="evaluate results against ground truth")
    esub = p.add_subparsers(dest="evaluate_command", required=True)
    p = esub.add_parser("masks", parents=[common], help="fwIOU, mIOU, F1 of pair or master change masks")
    _add_workspace_args(p)
    p.add_argument("--gt", type=Path, required=True, help="ground-truth masks DIR/<image name>.png")
    p.add_argument("--side", choices=["map", "query"], default="map")
    p.add_argument("--masks", choices=["pair", "master"], default="pair")
    p.add_argument("--region", choices=["common", "full"], default="common",
                   help="pixels scored: the pairs' common area, or every pixel")
    p.add_argument("--per", choices=["pair", "image"], default="pair",
                   help="pool every mask (pair) or weigh every image once (image)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_evaluate_masks)
    p = esub.add_parser("points", parents=[common], help="precision, recall, F1 of the changed 3D points")
    _add_workspace_args(p)
    p.add_argument("--gt", type=Path, required=True, help="points3D_state.txt: point3D_id state ...")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_evaluate_points)
    p = esub.add_parser("localization", parents=[common], help="the paper's localisation table")
    p.add_argument("--poses", type=Path, required=True, help="poses written by 'colmap-cd localize'")
    p.add_argument("--gt", type=Path, required=True, help="true poses, hloc format (cam_from_world)")
    p.add_argument("--names", type=Path, help="only these queries (one name per line)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_evaluate_localization)

    p = sub.add_parser("synth", parents=[common], help="build the synthetic street sample")
    p.add_argument("output", type=Path)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", choices=["small", "medium"], default="small")
    p.add_argument("--preset", choices=["default", "hard"], default="default",
                   help="hard: cast shadows that move between t0 and t1, a harsher light, each query's own "
                        "phone camera, exposure, white balance, motion blur and JPEG quality, and a "
                        "SIMPLE_RADIAL map camera (k1 -0.08)")
    p.add_argument("--map-k1", type=float,
                   help="radial distortion of the map camera: SIMPLE_RADIAL with this k1 (e.g. -0.12, "
                        "barrel); 0 keeps SIMPLE_PINHOLE (default: 0, or -0.08 with --preset hard). "
                        "Queries stay pinhole")
    p.add_argument("--num-workers", type=int, default=0, help="render processes (default: all cores)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.set_defaults(func=cmd_synth)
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


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(levelname)s: %(message)s")
    # COLMAP's own INFO/WARNING log lines are progress chatter here; errors still show.
    import pycolmap
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    try:
        return args.func(args)
    except InputError as e:
        print(f"colmap-cd: error: {e}", file=sys.stderr)
        return 2
    except (OSError, sqlite3.OperationalError) as e:
        message = _storage_error(e, args)
        if message is None:
            raise
        print(f"colmap-cd: error: {message}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("colmap-cd: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
