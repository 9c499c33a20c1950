"""colmap-cd report: a static HTML report of a workspace, readable offline in any browser.

    OUT/index.html          what was run and found: stage counts and times, results, metrics
                            (with ground truth), the localisation table, the map's top view
    OUT/pairs-NNN.html      detected pairs, ``per_page`` a page: query and map image, the query
                            warped onto the map (blended), inlier matches, the map's features
                            by state, both sides' change masks
    OUT/masters-NNN.html    master masks: mean mask, binary mask, mean of the aligned queries
    OUT/img/                JPEG thumbnails and the top view PNG the pages show

Nothing is fetched from the network. The folder is built beside OUT and moved into place when
complete, so a failed report leaves no half-written folder.
"""

from __future__ import annotations

import html
import json
import time
from dataclasses import dataclass
from datetime import datetime
from functools import partial
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from colmap_cd.colmap.outputs import check_output_folder, folder_written_atomically
from colmap_cd.colmap.workspace import ImageReader, Workspace, open_workspace
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.kernel.alignment import AlignOptions
from colmap_cd.kernel.homography import transfer
from colmap_cd.kernel.lens import ImageTransfer, lenses_by_image
from colmap_cd.kernel.matching import mutual_ratio_matches
from colmap_cd.kernel.metrics import confusion, scores
from colmap_cd.options import Options, option, progress_option, workers_option
from colmap_cd.registry import PIPELINE_ORDER
from colmap_cd.stages.aggregate import master_masks
from colmap_cd.stages.align import alignments
from colmap_cd.stages.detect import feature_votes, pair_mask
from colmap_cd.stages.evidence import STATE_RGB, STATES, summarise_changes
from colmap_cd.stages.executors import LocalExecutor, WorkerState
from colmap_cd.tools.evaluate import evaluate_masks, evaluate_points, ground_truth
from colmap_cd.tools.localize import evaluate_localization

STATE_COLOURS = {"changed": (0, 0, 255), "unchanged": (0, 200, 0), "no 3D point": (255, 80, 0),
                 "ignored": (160, 160, 160)}  # BGR


@dataclass
class ReportOptions(Options):
    out: Path = option(help="report folder (index.html and its images)", metavar="DIR")
    gt: Path | None = option(None, "ground truth: synth's gt/ folder (change_masks/, points3D_state.txt), its "
                             "change_masks/ folder, or a points3D_state.txt file", metavar="PATH")
    localization: tuple = option((), "a 'colmap-cd localize' results file to tabulate, as LABEL=RESULTS", repeat=True,
                                 metavar="LABEL=RESULTS")
    localization_gt: Path | None = option(None, "true poses of the localised images", metavar="FILE")
    per_page: int = option(25, "pairs or master masks per page")
    thumb_width: int = option(240, "thumbnail width", unit="px")
    overwrite: bool = option(False, "replace an existing report folder")
    num_workers: int = workers_option()
    progress: bool = progress_option()

    def check(self):
        self.require("per_page", self.per_page >= 1, "must be at least 1")
        self.require("thumb_width", self.thumb_width >= 1, "must be at least 1")


def parse_localization(specs, gt: Path | None) -> tuple:
    """``LABEL=FILE`` strings -> ((label, Path), ...); InputError for a malformed or missing one."""
    out = []
    for spec in specs or ():
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise InputError(f"--localization {spec!r}: expected LABEL=RESULTS.txt")
        if not Path(path).is_file():
            raise InputError("no such localisation results file", path=path)
        out.append((label, Path(path)))
    if out and gt is None:
        raise InputError("--localization needs --localization-gt (the true poses)")
    if gt is not None and not Path(gt).is_file():
        raise InputError("no such true poses file", path=gt)
    return tuple(out)


# --- images -----------------------------------------------------------------------------------

def _thumb(image: np.ndarray, width: int) -> np.ndarray:
    h, w = image.shape[:2]
    return cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


def _tint(image: np.ndarray, mask: np.ndarray, colour=(0, 0, 255)) -> np.ndarray:
    """The image with mask > 0 blended half-way to colour and outlined."""
    out = image.copy()
    on = mask > 0
    out[on] = (0.5 * out[on] + 0.5 * np.array(colour)).astype(np.uint8)
    contours, _ = cv2.findContours(on.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, colour, 2)
    return out


def _side_by_side(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, float, float]:
    """left | right at a common height; returns the canvas and both scale factors."""
    h = max(left.shape[0], right.shape[0])
    sl, sr = h / left.shape[0], h / right.shape[0]
    a = cv2.resize(left, (round(left.shape[1] * sl), h))
    b = cv2.resize(right, (round(right.shape[1] * sr), h))
    return np.hstack([a, b]), sl, sr


def inlier_matches(store: Store, query_id: int, map_id: int, map_from_query: ImageTransfer,
                   options: AlignOptions) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) query and (K, 2) map pixels of the mutual ratio-test matches that agree with the
    stored homography within ``max_error_px`` in pinhole pixels (the alignment's inliers,
    recomputed)."""
    kq, km = store.keypoints(query_id)[:, :2], store.keypoints(map_id)[:, :2]
    matches, _ = mutual_ratio_matches(store.descriptors(query_id), store.descriptors(map_id), options.ratio)
    if len(matches) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pq, pm = kq[matches[:, 0]].astype(np.float64), km[matches[:, 1]].astype(np.float64)
    error = transfer(map_from_query.H, map_from_query.source_pinhole(pq)) - map_from_query.target_pinhole(pm)
    ok = np.linalg.norm(error, axis=1) <= options.max_error_px
    return pq[ok], pm[ok]


def _matches_image(query, map_image, pq, pm, width: int, max_lines: int = 60) -> np.ndarray:
    canvas, sq, sm = _side_by_side(query, map_image)
    offset = query.shape[1] * sq
    step = max(1, len(pq) // max_lines)
    for (xq, yq), (xm, ym) in zip(pq[::step], pm[::step]):
        cv2.line(canvas, (int(xq * sq), int(yq * sq)), (int(xm * sm + offset), int(ym * sm)), (0, 255, 0), 1,
                 cv2.LINE_AA)
    return _thumb(canvas, 2 * width)


def _features_image(map_image, keypoints, votes, width: int) -> np.ndarray:
    out = map_image.copy()
    radius = max(2, round(map_image.shape[1] / width * 1.5))
    for idx, state, reason in votes:
        key = "no 3D point" if state == "ignored" and reason == "no 3D point" else state
        x, y = keypoints[idx, :2]
        cv2.circle(out, (int(x), int(y)), radius, STATE_COLOURS[key], -1)
    return _thumb(out, width)


class PairPanels(WorkerState):
    """A worker's read-only connection and what it needs to draw the panels of detected pairs
    into the report's img/ folder."""

    def __init__(self, ws: Workspace, folder: Path, width: int, align_options: AlignOptions, gt_masks: Path | None):
        self.store = Store(ws.database, readonly=True)
        self.reader = ImageReader(ws, self.store)
        self.names = {i: im.name for i, im in self.reader.images.items()}
        self.alignments = {a["pair_id"]: a for a in alignments(self.store)}
        self.lens = lenses_by_image(self.store.images(), self.store.cameras())
        self.writer = _Writer(folder, create=False)
        self.width, self.align_options, self.gt_masks = width, align_options, gt_masks


def render_pair(worker: PairPanels, item) -> tuple[int, tuple[str, list]]:
    """One work unit: ((pair row), page name) -> (pair_id, (HTML block, index table row))."""
    (pair_id, query_id, map_id, distance, angle, _, _), page = item
    store, names, width, w = worker.store, worker.names, worker.width, worker.writer
    a = worker.alignments[pair_id]
    to_map = ImageTransfer(a["H"], worker.lens[query_id], worker.lens[map_id])
    query, _ = worker.reader.read(query_id)
    map_image, _ = worker.reader.read(map_id)
    map_size = (map_image.shape[1], map_image.shape[0])
    map_mask, query_mask = pair_mask(store, pair_id, "map"), pair_mask(store, pair_id, "query")
    warped = to_map.warp(query, map_size)
    covered = to_map.footprint((query.shape[1], query.shape[0]), map_size)
    blend = map_image.copy()
    blend[covered] = (0.5 * map_image[covered] + 0.5 * warped[covered]).astype(np.uint8)
    pq, pm = inlier_matches(store, query_id, map_id, to_map, worker.align_options)
    tag = f"p{pair_id}"
    images_pair = _thumb(_side_by_side(query, map_image)[0], 2 * width)
    matches = _matches_image(query, map_image, pq, pm, width)
    features = _features_image(map_image, store.keypoints(map_id), feature_votes(store, pair_id), width)
    masks = _thumb(_side_by_side(_tint(query, query_mask), _tint(map_image, map_mask))[0], 2 * width)
    overlay = _thumb(blend, width)
    f1 = ""
    if worker.gt_masks is not None:
        truth = cv2.imread(str(worker.gt_masks / Path(names[map_id]).with_suffix(".png")), cv2.IMREAD_GRAYSCALE)
        if truth is not None and truth.shape == map_mask.shape:
            f1 = f", map mask F1 {scores(confusion(truth, map_mask))['F1']:.3f}"
    changed = 100 * (map_mask > 0).mean()
    caption = (f"pair {pair_id}: query {names[query_id]} / map {names[map_id]}, {distance:.2f} m, "
               f"{angle:.2f} rad; {a['model']}, {a['num_inliers']} inliers; map side {changed:.1f} % changed{f1}")
    block = (f"<div class=pair id={tag}><p>{html.escape(caption)}</p><div class=row>"
             + _img(w.image(f"{tag}_images.jpg", images_pair), images_pair, "query | map")
             + _img(w.image(f"{tag}_overlay.jpg", overlay), overlay, "query warped onto the map, blended")
             + _img(w.image(f"{tag}_features.jpg", features), features, "map features by state")
             + "</div><div class=row>"
             + _img(w.image(f"{tag}_matches.jpg", matches), matches, f"{len(pq)} inlier matches")
             + _img(w.image(f"{tag}_masks.jpg", masks), masks, "change masks: query | map")
             + "</div></div>")
    row = [f"<a href='{page}#{tag}'>{pair_id}</a>", html.escape(names[query_id]), html.escape(names[map_id]),
           a["model"], a["num_inliers"], f"{changed:.1f}"]
    return pair_id, (block, row)


POINT_COLOURS = {"unchanged": "tab:green", "unknown": "tab:purple", "changed": "red"}  # drawn in this order


def ground_plane(model) -> tuple[list, np.ndarray, np.ndarray, np.ndarray]:
    """The map seen from above: (registered images, their centres (I, 3) and viewing directions
    (I, 3) in the world, plane (3, 2)). ``xyz @ plane`` puts world points on the ground plane,
    the one orthogonal to the cameras' mean up direction: x to the right of the mean view, y
    along it (metres)."""
    images = [model.images[i] for i in sorted(model.reg_image_ids())]
    poses = [im.cam_from_world() for im in images]
    centres = np.array([p.inverse().translation for p in poses]).reshape(-1, 3)
    ups = np.array([-p.rotation.matrix()[1] for p in poses])  # camera -y in world
    forwards = np.array([p.rotation.matrix()[2] for p in poses]).reshape(-1, 3)
    up = ups.mean(0)
    up /= np.linalg.norm(up)
    # In-plane axes: the mean viewing direction's ground part, and the up x it.
    f = forwards.mean(0) - up * (forwards.mean(0) @ up)
    if np.linalg.norm(f) < 1e-6:
        f = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    e1 = f / np.linalg.norm(f)
    e2 = np.cross(up, e1)
    return images, centres, forwards, np.stack([e2, e1], axis=1)


def map_view_data(model, points: list[dict], query_names: list[str], query_centres: np.ndarray,
                  significant: set, pairs_by_map: dict[int, list]) -> dict:
    """What the report's interactive map view draws, on the ground plane (metres): every 3D
    point [x, y, state index (-1: no votes), confidence, votes changed, votes total, id], the map
    cameras [x, y, dx, dy, name, significant, their pairs [query name, link]], the queries
    [x, y, name]."""
    images, centres, forwards, plane = ground_plane(model)
    judged = {p["point3D_id"]: p for p in points}
    rows = []
    for point_id, point in model.points3D.items():
        x, y = point.xyz @ plane
        p = judged.get(int(point_id))
        rows.append([round(float(x), 3), round(float(y), 3), -1 if p is None else STATES.index(p["state"]),
                     None if p is None else round(float(p["confidence"]), 3),
                     None if p is None else p["votes_changed"], None if p is None else p["votes_total"],
                     int(point_id)])
    c2, d2 = centres @ plane, forwards @ plane
    cameras = [[round(float(c[0]), 3), round(float(c[1]), 3), round(float(d[0]), 3), round(float(d[1]), 3),
                im.name, im.image_id in significant, pairs_by_map.get(im.image_id, [])]
               for im, c, d in zip(images, c2, d2)]
    q2 = query_centres @ plane if len(query_centres) else np.zeros((0, 2))
    queries = [[round(float(q[0]), 3), round(float(q[1]), 3), name] for q, name in zip(q2, query_names)]
    return {"states": list(STATES), "colours": [list(STATE_RGB[s]) for s in STATES], "points": rows,
            "cameras": cameras, "queries": queries}


def top_view(model, point_states: dict, query_centres: np.ndarray, significant: set, path: Path) -> None:
    """A matplotlib top view of the map: 3D points coloured by state (point_states: point3D_id
    -> changed / unchanged / unknown; grey without votes), map cameras (significantly changed
    images outlined), query positions. The ground plane is the one orthogonal to the
    cameras' mean up direction."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    images, centres, forwards, plane = ground_plane(model)

    ids = np.array(list(model.points3D.keys()))
    xyz = np.array([model.points3D[i].xyz for i in ids]).reshape(-1, 3)
    state = np.array([point_states.get(int(i), "") for i in ids], dtype=object)
    p2 = xyz @ plane
    c2, d2 = centres @ plane, forwards @ plane
    span = np.ptp(np.vstack([c2, np.percentile(p2, [1, 99], axis=0)]) if len(p2) else c2, axis=0) + 2.0
    aspect = float(np.clip(span[1] / span[0], 0.4, 2.5))
    fig, ax = plt.subplots(figsize=(8, 1.0 + 6.5 * aspect) if aspect < 1 else (1.5 + 7.5 / aspect, 8), dpi=100)
    none = state == ""
    ax.scatter(p2[none, 0], p2[none, 1], s=0.5, c="0.6", label="3D points without votes", rasterized=True)
    for name, colour in POINT_COLOURS.items():
        these = state == name
        ax.scatter(p2[these, 0], p2[these, 1], s=2 if name == "changed" else 0.8, c=colour,
                   label=f"{name} 3D points", rasterized=name != "changed")
    arrow = 0.04 * float(span.max())  # viewing directions, drawn this long (m)
    ax.quiver(c2[:, 0], c2[:, 1], d2[:, 0], d2[:, 1], color="tab:blue", angles="xy", scale_units="xy",
              scale=1.0 / arrow, width=0.003)
    ax.scatter(c2[:, 0], c2[:, 1], s=12, c="tab:blue", label="map cameras")
    sig = np.array([im.image_id in significant for im in images], bool)
    if sig.any():
        ax.scatter(c2[sig, 0], c2[sig, 1], s=70, facecolors="none", edgecolors="red", linewidths=1.5,
                   label="significantly changed images")
    if len(query_centres):
        q2 = query_centres @ plane
        ax.scatter(q2[:, 0], q2[:, 1], s=14, marker="x", c="tab:orange", label="queries")
    # Frame the street (the cameras and the bulk of the points), not the few far-off points.
    both = np.vstack([c2, np.percentile(p2, [1, 99], axis=0)]) if len(p2) else c2
    low, high = both.min(0), both.max(0)
    pad = 0.05 * (high - low).max() + 1.0
    ax.set_xlim(low[0] - pad, high[0] + pad)
    ax.set_ylim(low[1] - pad, high[1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("metres")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.07), ncol=3, fontsize=8, markerscale=2)
    ax.set_title("Top view of the map")
    fig.tight_layout()
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


# --- HTML -------------------------------------------------------------------------------------

STYLE = """body{font:14px/1.4 system-ui,sans-serif;margin:1.5em;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.5em}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}th{background:#f0f0f0}
.pair,.master{border-top:1px solid #ccc;padding:.6em 0}
.row{display:flex;flex-wrap:wrap;gap:8px;margin-bottom:6px}
figure{margin:0}figcaption{font-size:12px;color:#555}img{display:block;background:#eee}
.broken{outline:3px solid red}nav a{margin-right:.6em}
.key span{display:inline-block;width:10px;height:10px;margin:0 3px}
.mapview{display:flex;gap:12px;align-items:flex-start}#mapview{border:1px solid #ccc;cursor:grab}
#mappairs{max-width:300px;font-size:13px}#maptip{position:absolute;display:none;background:#ffe;
border:1px solid #999;padding:2px 6px;font-size:12px;pointer-events:none}"""
# Each page records whether its images loaded (data-images-loaded / -total on <body>, broken
# ones outlined in red), so a reader, or a test in a real browser, sees a missing file at once.
CHECK_IMAGES = """<script>window.addEventListener('load',function(){var all=document.images,ok=0;
for(var i=0;i<all.length;i++){if(all[i].complete&&all[i].naturalWidth>0){ok++}else{all[i].className+=' broken'}}
document.body.setAttribute('data-images-total',all.length);document.body.setAttribute('data-images-loaded',ok);
document.body.setAttribute('data-load-ms',Math.round(performance.now()));});</script>"""


# The index's interactive map view: the data is written into the page (it works offline), drawn
# on a canvas from above; wheel zooms, drag pans, hover names a point or camera, a click on a map
# camera lists its pairs with links to their pages. Once drawn, <body data-map-points=N> says how
# many points it drew.
MAP_VIEW = """<div class=mapview><canvas id=mapview width=960 height=640></canvas><div id=mappairs>
<p>Wheel: zoom; drag: pan; hover: a point's id, state, confidence and votes; click a map camera
(blue): its pairs.</p></div></div><div id=maptip></div>
<script>(function(){
var D=JSON.parse(document.getElementById('mapdata').textContent),cv=document.getElementById('mapview'),
g=cv.getContext('2d'),tip=document.getElementById('maptip'),side=document.getElementById('mappairs'),
P=D.points,C=D.cameras,Q=D.queries,W=cv.width,H=cv.height;
function q(a,f){var b=a.slice().sort(function(x,y){return x-y});return b.length?b[Math.floor(f*(b.length-1))]:0}
var xs=C.map(function(c){return c[0]}).concat(P.map(function(p){return p[0]})),
ys=C.map(function(c){return c[1]}).concat(P.map(function(p){return p[1]}));
var x0=q(xs,.01),x1=q(xs,.99),y0=q(ys,.01),y1=q(ys,.99),cx=(x0+x1)/2,cy=(y0+y1)/2,
k=0.9*Math.min(W/Math.max(x1-x0,1),H/Math.max(y1-y0,1));
function X(x){return (x-cx)*k+W/2}function Y(y){return H/2-(y-cy)*k}
function colour(s){return s<0?'rgb(160,160,160)':'rgb('+D.colours[s].join(',')+')'}
function draw(){g.fillStyle='#fff';g.fillRect(0,0,W,H);var n=0;
[-1,1,2,0].forEach(function(s){g.fillStyle=colour(s);P.forEach(function(p){if(p[2]!==s)return;
var u=X(p[0]),v=Y(p[1]);if(u<0||v<0||u>W||v>H)return;var r=s===0?2.5:1.5;g.fillRect(u-r/2,v-r/2,r,r);n++})});
C.forEach(function(c){var u=X(c[0]),v=Y(c[1]);g.strokeStyle='#1f77b4';g.beginPath();g.moveTo(u,v);
g.lineTo(u+12*c[2],v-12*c[3]);g.stroke();g.fillStyle='#1f77b4';g.beginPath();g.arc(u,v,3.5,0,7);g.fill();
if(c[5]){g.strokeStyle='red';g.beginPath();g.arc(u,v,8,0,7);g.stroke()}});
g.strokeStyle='#ff7f0e';Q.forEach(function(c){var u=X(c[0]),v=Y(c[1]);g.beginPath();g.moveTo(u-3,v-3);
g.lineTo(u+3,v+3);g.moveTo(u+3,v-3);g.lineTo(u-3,v+3);g.stroke()});
document.body.setAttribute('data-map-points',n)}
function nearest(list,u,v,d){var best=null,bd=d*d;list.forEach(function(p){var du=X(p[0])-u,dv=Y(p[1])-v,
e=du*du+dv*dv;if(e<bd){bd=e;best=p}});return best}
var drag=null;cv.addEventListener('wheel',function(e){e.preventDefault();var r=cv.getBoundingClientRect(),
u=e.clientX-r.left,v=e.clientY-r.top,x=(u-W/2)/k+cx,y=(H/2-v)/k+cy,f=e.deltaY<0?1.25:0.8;k*=f;
cx=x-(u-W/2)/k;cy=y-(H/2-v)/k;draw()});
cv.addEventListener('mousedown',function(e){drag=[e.clientX,e.clientY,cx,cy]});
window.addEventListener('mouseup',function(){drag=null});
cv.addEventListener('mousemove',function(e){var r=cv.getBoundingClientRect(),u=e.clientX-r.left,v=e.clientY-r.top;
if(drag){cx=drag[2]-(e.clientX-drag[0])/k;cy=drag[3]+(e.clientY-drag[1])/k;draw();return}
var c=nearest(C,u,v,6),p=c?null:nearest(P,u,v,5),t='';
if(c){t='map image '+c[4]+(c[5]?' (significantly changed)':'')+': '+c[6].length+' pairs'}
else if(p){t='3D point '+p[6]+': '+(p[2]<0?'no votes':D.states[p[2]]+', confidence '+p[3]+', votes changed '
+p[4]+' of '+p[5])}
tip.textContent=t;tip.style.display=t?'block':'none';tip.style.left=(e.pageX+12)+'px';tip.style.top=(e.pageY+12)+'px'});
cv.addEventListener('click',function(e){var r=cv.getBoundingClientRect(),c=nearest(C,e.clientX-r.left,
e.clientY-r.top,8);if(!c)return;side.innerHTML='';var h=document.createElement('p');h.textContent=c[4]+': '+
c[6].length+' detected pairs';side.appendChild(h);c[6].forEach(function(pr){var a=document.createElement('a');
a.href=pr[1];a.textContent=pr[0];side.appendChild(a);side.appendChild(document.createElement('br'))})});
draw()})();</script>"""


def _map_view(data: dict) -> str:
    """The interactive map view with its data (map_view_data) in the page."""
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    return f"<script type=application/json id=mapdata>{payload}</script>{MAP_VIEW}"


def _page(title: str, nav: str, body: str) -> str:
    return (f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style>{CHECK_IMAGES}</head><body><nav>{nav}</nav><h1>{html.escape(title)}</h1>"
            f"{body}</body></html>\n")


def _table(header, rows, cls: str = "") -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table class='{cls}'><tr>{head}</tr>{body}</table>"


def _img(src: str, image: np.ndarray, caption: str) -> str:
    h, w = image.shape[:2]
    return (f"<figure><img src='{src}' width={w} height={h} alt='{html.escape(caption)}'>"
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.3f}"
    return html.escape(str(value))


class _Writer:
    def __init__(self, folder: Path, create: bool = True):
        self.folder = folder
        if create:
            (folder / "img").mkdir(parents=True)

    def image(self, name: str, image: np.ndarray, quality: int = 85) -> str:
        path = self.folder / "img" / name
        if not cv2.imwrite(str(path), image, [cv2.IMWRITE_JPEG_QUALITY, quality]):
            raise OSError(f"could not write {path}")
        return f"img/{name}"

    def page(self, name: str, text: str) -> None:
        (self.folder / name).write_text(text, encoding="utf-8")


def _seconds(run: dict) -> float | None:
    if not run["finished_at"]:
        return None
    return (datetime.fromisoformat(run["finished_at"]) - datetime.fromisoformat(run["started_at"])).total_seconds()


def _stage_rows(runs: list[dict]) -> list[list[str]]:
    """The latest run of each stage: status, what it did, seconds."""
    latest = {}
    for run in runs:
        latest[run["stage"]] = run
    known = PIPELINE_ORDER
    order = sorted(latest, key=lambda s: (known.index(s) if s in known else len(known), s))
    rows = []
    for stage in order:
        run = latest[stage]
        counts = run["counts"] or {}
        did = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in counts.items()
                        if isinstance(v, (int, float)) and not isinstance(v, bool))
        sec = _seconds(run)  # cd_runs records whole seconds
        rows.append([html.escape(stage), html.escape(run["status"]), html.escape(did or ("skipped" if counts.get(
            "skipped") else "")), "" if sec is None else f"{sec:.0f}"])
    return rows


def _pages(prefix: str, n_items: int, per_page: int) -> list[str]:
    return [f"{prefix}-{i + 1:03d}.html" for i in range(max(1, -(-n_items // per_page)))] if n_items else []


def _nav(pair_pages, master_pages) -> str:
    links = ["<a href='index.html'>summary</a>"]
    links += [f"<a href='{p}'>pairs {i + 1}</a>" for i, p in enumerate(pair_pages)]
    links += [f"<a href='{p}'>masters {i + 1}</a>" for i, p in enumerate(master_pages)]
    return " ".join(links)


def write_report(ws: Workspace, options: ReportOptions) -> dict:
    """Write the report folder; returns {"index": path, "pairs": n, "masters": n, "pages": n}."""
    out = Path(options.out)
    check_output_folder(out, options.overwrite)
    if not out.parent.is_dir():
        raise InputError("no such folder", path=out.parent)
    truth = ground_truth(options.gt) if options.gt is not None else None
    gt_masks, gt_points = (truth.masks, truth.points) if truth is not None else (None, None)
    localization = [(label, evaluate_localization(path, options.localization_gt))
                    for label, path in parse_localization(options.localization, options.localization_gt)]

    store, model = open_workspace(ws, readonly=True)
    try:
        with folder_written_atomically(out, options.overwrite) as tmp:
            result = _write(ws, store, model, _Writer(tmp), options, gt_masks, gt_points, localization)
    finally:
        store.close()
    result["index"] = out / "index.html"
    return result


def _write(ws, store, model, w: _Writer, options: ReportOptions, gt_masks, gt_points, localization) -> dict:
    started = time.perf_counter()
    width = options.thumb_width
    reader = ImageReader(ws, store)
    names = {i: im.name for i, im in reader.images.items()}
    runs = store.runs()
    align_run = store.last_finished_run_options("align", {}) or {}
    align_options = AlignOptions(ratio=align_run.get("ratio", AlignOptions.ratio),
                                 max_error_px=align_run.get("max_error_px", AlignOptions.max_error_px))
    all_pairs = store.pairs()
    detected = [p for p in all_pairs if p.status == "detected"]
    masters = master_masks(store, with_mean_query=True)
    changes = (summarise_changes(ws, model=model, states=STATES) if store.results_options("evidence") is not None
               else None)
    pair_pages = _pages("pairs", len(detected), options.per_page)
    master_pages = _pages("masters", len(masters), options.per_page)
    nav = _nav(pair_pages, master_pages)

    # Pair pages: the panels are drawn in worker processes, the pages assembled here in order.
    page_of = {p.pair_id: pair_pages[i // options.per_page] for i, p in enumerate(detected)}
    make_state = partial(PairPanels, ws, w.folder, width, align_options, gt_masks)
    units = [(p, page_of[p.pair_id]) for p in detected]
    panels = dict(LocalExecutor(options.num_workers).map(units, render_pair, make_state, options.progress,
                                                         unit="pair", desc="report pairs"))
    pair_rows = [panels[p.pair_id][1] for p in detected]
    key = ("<p class=key>map features: " + "".join(
        f"<span style='background:rgb({c[2]},{c[1]},{c[0]})'></span>{html.escape(k)} "
        for k, c in STATE_COLOURS.items()) + "</p>")
    for page_no, page in enumerate(pair_pages):
        blocks = [panels[p.pair_id][0] for p in detected[page_no * options.per_page:(page_no + 1) * options.per_page]]
        w.page(page, _page(f"Detected pairs, page {page_no + 1} of {len(pair_pages)}", nav, key + "".join(blocks)))

    # Master pages.
    master_rows = []
    bar = tqdm(total=len(masters), desc="report master masks", unit="image", disable=not options.progress)
    significant = {i["image_id"] for i in changes["images"] if i["significant"]} if changes else set()
    for page_no, page in enumerate(master_pages):
        blocks = []
        for m in masters[page_no * options.per_page:(page_no + 1) * options.per_page]:
            image_id = m["map_image_id"]
            map_image, _ = reader.read(image_id)
            tag = f"m{image_id}"
            heat = _thumb(cv2.applyColorMap(m["mean"], cv2.COLORMAP_INFERNO), width)
            binary = _thumb(_tint(map_image, m["binary"]), width)
            thumb = _thumb(map_image, width)
            parts = [_img(w.image(f"{tag}_image.jpg", thumb), thumb, "map image"),
                     _img(w.image(f"{tag}_mean.jpg", heat), heat, "mean of the pair masks"),
                     _img(w.image(f"{tag}_binary.jpg", binary), binary, f"master mask (mean >= {m['threshold']:.2f})")]
            if m["mean_query"] is not None:
                mean_query = _thumb(m["mean_query"], width)
                parts.append(_img(w.image(f"{tag}_queries.jpg", mean_query), mean_query,
                                  "mean of the aligned supporting queries"))
            f1 = ""
            if gt_masks is not None:
                truth = cv2.imread(str(gt_masks / Path(names[image_id]).with_suffix(".png")), cv2.IMREAD_GRAYSCALE)
                if truth is not None and truth.shape == m["binary"].shape:
                    f1 = f", F1 {scores(confusion(truth, m['binary']))['F1']:.3f}"
            flag = "; significantly changed" if image_id in significant else ""
            caption = (f"{names[image_id]}: {m['num_pairs']} pairs, {100 * (m['binary'] > 0).mean():.1f} % "
                       f"changed{f1}{flag}")
            blocks.append(f"<div class=master id={tag}><p>{html.escape(caption)}</p><div class=row>"
                          + "".join(parts) + "</div></div>")
            master_rows.append([f"<a href='{page}#{tag}'>{html.escape(names[image_id])}</a>", m["num_pairs"],
                                f"{100 * (m['binary'] > 0).mean():.1f}", "yes" if image_id in significant else ""])
            bar.update()
        w.page(page, _page(f"Master masks, page {page_no + 1} of {len(master_pages)}", nav, "".join(blocks)))
    bar.close()

    # Index.
    status = [p.status for p in all_pairs]
    query_ids = store.query_image_ids()
    sections = [f"<p>Workspace <code>{html.escape(str(ws.root))}</code>: {len(model.reg_image_ids())} map images, "
                f"{model.num_points3D()} 3D points, {len(query_ids)} query images. Report written "
                f"{datetime.now().isoformat(timespec='seconds')}.</p>"]
    summary = [["pairs selected", len(status)], ["aligned", sum(s in ("aligned", "detected") for s in status)],
               ["rejected", status.count("rejected")], ["with change masks", len(detected)],
               ["master masks", len(masters)]]
    if changes:
        s = changes["summary"]
        summary += [["3D points changed", s["points_changed"]],
                    ["of them marked by master masks (direct, indirect)",
                     f"{s['points_changed_direct']}, {s['points_changed_indirect']}"],
                    ["3D points unchanged", s["points_unchanged"]],
                    ["3D points unknown (too little evidence)", s["points_unknown"]],
                    [f"significantly changed map images (>= {100 * changes['significant_fraction']:.0f} % "
                     "of their 3D-backed features)", s["significant_images"]]]
    sections.append("<h2>Results</h2>" + _table(["", "count"], [[html.escape(k), v] for k, v in summary]))
    sections.append("<h2>Stages</h2><p>The latest run of each stage.</p>"
                    + _table(["stage", "status", "did", "seconds"], _stage_rows(runs)))
    metrics = []
    if gt_masks is not None and detected:
        for label, kwargs in (("pair masks, map side, common area", dict(masks="pair", region="common")),
                              ("pair masks, query side, common area", dict(side="query", masks="pair",
                                                                           region="common")),
                              ("master masks, full image", dict(masks="master", region="full"))):
            if kwargs.get("masks") == "master" and not masters:
                continue
            r = evaluate_masks(ws, gt_masks, **kwargs)
            metrics.append([html.escape(label), r.num_masks] + [_fmt(r.pooled[k]) for k in
                                                               ("fwIOU", "mIOU", "F1", "precision", "recall")])
    if metrics:
        sections.append("<h2>Change masks against ground truth</h2>" + _table(
            ["masks", "n", "fwIOU", "mIOU", "F1", "precision", "recall"], metrics))
    if gt_points is not None and changes:
        r = evaluate_points(ws, gt_points, model=model)
        rows = [[html.escape(k)] + [_fmt(v[m]) for m in ("precision", "recall", "F1")]
                for k, v in r.items() if isinstance(v, dict) and "precision" in v]
        if rows:
            sections.append("<h2>Changed 3D points against ground truth</h2>"
                            + _table(["points", "precision", "recall", "F1"], rows))
    if localization:
        rows = [[html.escape(label), r["localized"], r["queries"], f"{r['median_inliers']:.0f}",
                 f"{r['median_error_m']:.3f}", f"{r['median_rotation_deg']:.2f}", f"{100 * r['within_1m']:.0f}",
                 f"{100 * r['within_1_3m']:.0f}", f"{100 * r['beyond_3m']:.0f}", f"{r['seconds_per_query']:.2f}"]
                for label, r in localization]
        sections.append("<h2>Localisation</h2>" + _table(
            ["map", "localised", "queries", "median inliers", "median error (m)", "median rotation (deg)",
             "0-1 m %", "1-3 m %", "> 3 m %", "s/query"], rows))
    _, rotations, translations = store.query_poses()
    query_centres = -np.einsum("qji,qj->qi", rotations, translations)  # -R^T t: the VPS camera centres
    top = w.folder / "img" / "top_view.png"
    top_view(model, {p["point3D_id"]: p["state"] for p in changes["points"]} if changes else {}, query_centres,
             significant, top)
    top_image = cv2.imread(str(top))
    pairs_by_map: dict[int, list] = {}
    for p in detected:
        pairs_by_map.setdefault(p.map_image_id, []).append([names[p.query_image_id],
                                                            f"{page_of[p.pair_id]}#p{p.pair_id}"])
    query_order, _, _ = store.query_poses()
    view = map_view_data(model, changes["points"] if changes else [], [names[int(i)] for i in query_order],
                         query_centres, significant, pairs_by_map)
    sections.append("<h2>Map view</h2><p>3D points by state (changed red, unknown purple, unchanged green, "
                    "no votes grey), map cameras (blue, significantly changed ones ringed red), queries "
                    "(orange).</p>" + _map_view(view))
    sections.append("<h2>Top view</h2>" + _img("img/top_view.png", top_image,
                                               "3D points by state (changed red, unknown purple, unchanged green, "
                                               "no votes grey), map cameras, queries"))
    if changes and significant:
        rows = [[html.escape(i["name"]), i["features_3d"], i["changed"], f"{100 * i['fraction']:.1f}"]
                for i in sorted(changes["images"], key=lambda i: -i["fraction"]) if i["significant"]]
        sections.append(f"<h2>Significantly changed map images ({len(rows)})</h2>" + _table(
            ["map image", "3D-backed features", "on changed 3D points", "share %"], rows))
    if pair_rows:
        sections.append(f"<h2>Detected pairs ({len(pair_rows)})</h2>" + _table(
            ["pair", "query", "map image", "model", "inliers", "map side changed %"], pair_rows))
    if master_rows:
        sections.append(f"<h2>Master masks ({len(master_rows)})</h2>" + _table(
            ["map image", "pairs", "changed %", "significantly changed"], master_rows))
    sections.append(f"<p>Built in {time.perf_counter() - started:.1f} s.</p>")
    w.page("index.html", _page("colmap_cd report", nav, "".join(sections)))
    (w.folder / "report.json").write_text(json.dumps({"pairs": len(detected), "masters": len(masters),
                                                       "localization": dict(localization)}, indent=1))
    return {"pairs": len(detected), "masters": len(masters), "pages": 1 + len(pair_pages) + len(master_pages)}
