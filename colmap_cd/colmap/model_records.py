"""A COLMAP model as keyed records, the delta between two models, and a model rebuilt from a base
and deltas (releases.py keeps map versions this way).

A model's records are the lines of its text format (COLMAP's ``write_text``, full precision)
keyed by id, per file: cameras, rigs, frames, points3D (one line each) and images (the header
line and the points2D line). Text is exact: a model read back from its records writes the same
binary files. A delta from model A to B lists, per file, the ids B no longer has, the records B
adds or changes and, for an image whose keypoints stay and only their 3D points change (what
removing a changed point's observations does), just the (point2D_idx, point3D_id) pairs that
changed: a version costs storage in proportion to its change.
"""

from __future__ import annotations

import hashlib
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pycolmap

FILES = ("cameras", "rigs", "frames", "images", "points3D")
REMOVE, SET, POINT_IDS = "remove", "set", "point_ids"

Records = dict[str, dict[int, str]]  # file -> {id: record text}


@dataclass(frozen=True)
class Change:
    file: str  # one of FILES
    key: int  # the camera, rig, frame, image or point3D id
    kind: str  # REMOVE, SET (the whole record) or POINT_IDS (an image's observations)
    payload: str | None  # the record (SET), "idx:id idx:id ..." (POINT_IDS), None (REMOVE)


def model_records(model: pycolmap.Reconstruction) -> Records:
    """The model's records (its text format, keyed by id)."""
    with tempfile.TemporaryDirectory(prefix="colmap_cd_records_") as tmp:
        model.write_text(tmp)
        return {name: _read_records(Path(tmp) / f"{name}.txt", lines_per_record=2 if name == "images" else 1)
                for name in FILES}


def _read_records(path: Path, lines_per_record: int) -> dict[int, str]:
    if not path.is_file():
        return {}
    lines = path.read_text().split("\n")
    start = next((i for i, line in enumerate(lines) if not line.startswith("#")), len(lines))
    body = lines[start:]
    if body and body[-1] == "" and (lines_per_record == 1 or len(body) % lines_per_record == 1):
        body = body[:-1]  # the file's final newline (an image's points2D line may itself be empty)
    records = {}
    for i in range(0, len(body) - lines_per_record + 1, lines_per_record):
        record = "\n".join(body[i:i + lines_per_record])
        records[int(record.split(" ", 1)[0])] = record
    return records


def records_model(records: Records) -> pycolmap.Reconstruction:
    """The model the records describe."""
    with tempfile.TemporaryDirectory(prefix="colmap_cd_records_") as tmp:
        write_records(records, Path(tmp))
        return pycolmap.Reconstruction(tmp)


def write_records(records: Records, folder: Path) -> None:
    """The records as a COLMAP text model in ``folder`` (ids ascending, no comment lines)."""
    for name in FILES:
        text = "".join(records[name][k] + "\n" for k in sorted(records[name]))
        (folder / f"{name}.txt").write_text(text)


def records_digest(records: Records) -> str:
    """sha256 of the records, in file and id order."""
    h = hashlib.sha256()
    for name in FILES:
        for key in sorted(records[name]):
            h.update(f"{name} {key}\n".encode())
            h.update(records[name][key].encode())
    return h.hexdigest()


def delta(old: Records, new: Records) -> list[Change]:
    """The changes that turn ``old`` into ``new`` (apply(old, delta(old, new)) == new)."""
    changes = []
    for name in FILES:
        before, after = old[name], new[name]
        changes += [Change(name, k, REMOVE, None) for k in sorted(before.keys() - after.keys())]
        for k in sorted(after):
            if before.get(k) == after[k]:
                continue
            patch = _point_id_patch(before[k], after[k]) if name == "images" and k in before else None
            changes.append(Change(name, k, POINT_IDS, patch) if patch is not None else Change(name, k, SET, after[k]))
    return changes


def apply(records: Records, changes: list[Change]) -> Records:
    """A copy of ``records`` with ``changes`` applied."""
    out = {name: dict(records[name]) for name in FILES}
    for c in changes:
        if c.kind == REMOVE:
            del out[c.file][c.key]
        elif c.kind == SET:
            out[c.file][c.key] = c.payload
        else:
            header, points = out[c.file][c.key].split("\n")
            tokens = points.split(" ")
            for item in c.payload.split(" ") if c.payload else ():
                idx, point3D_id = item.split(":")
                tokens[3 * int(idx) + 2] = point3D_id
            out[c.file][c.key] = header + "\n" + " ".join(tokens)
    return out


def _point_id_patch(before: str, after: str) -> str | None:
    """"idx:id ..." when only the point3D ids of an image's points2D differ, else None."""
    header_a, points_a = before.split("\n")
    header_b, points_b = after.split("\n")
    a, b = points_a.split(" "), points_b.split(" ")
    if header_a != header_b or len(a) != len(b):  # (COLMAP ends the line with a space: one "" token)
        return None
    if any(a[i] != b[i] for i in range(len(a)) if i % 3 != 2):
        return None
    return " ".join(f"{i // 3}:{b[i]}" for i in range(2, len(a), 3) if a[i] != b[i])

