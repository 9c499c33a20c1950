"""Real photographs through the whole pipeline: a COLMAP 3.8 map of five of Strecha's
fountain-P11 photos, two others as queries localised by `colmap-cd localize`, a poster planted
on the wall with exact ground truth (benchmarks/real_photos.py, the benchmark's code)."""

import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from real_photos import DATA, one_set  # noqa: E402

pytestmark = pytest.mark.slow
SUBSET = [f"{i:04d}.jpg" for i in range(3, 10)]  # 0004 and 0007 are the queries (every third from the second)


@pytest.fixture(scope="module")
def fountain(tmp_path_factory):
    if not (DATA / "fountain-P11" / "images").is_dir():
        pytest.skip(f"{DATA}: the strecha_dev data set is not on this machine")
    work = tmp_path_factory.mktemp("real")
    gates = work / "gates.toml"
    gates.write_text('[pairs]\nselection = "gates"\n')
    return work, gates


def test_the_defaults_find_a_poster_on_real_photos_the_papers_gates_miss(fountain):
    work, gates_config = fountain
    row = one_set(DATA, "fountain-P11", work, 3, None, subset=SUBSET)
    assert (row["map"], row["queries"], row["registered"]) == (5, 2, 5) and row["localized"] == 2
    assert row["vps_error_m"] < 0.1  # the localiser on real photos: centimetres
    # Measured with the defaults (2026-12-20): 6 pairs aligned, 613 changed points, P / R 0.980 /
    # 0.966, 0.40 % of the points marked on the unchanged photos, 0 of 229 car points (the
    # benchmark's 7 / 4 split: 0.998 / 0.971, 0.02 %).
    assert row["aligned"] >= 2 and row["changed_points"] > 500
    assert row["precision"] >= 0.93 and row["recall"] >= 0.92
    assert row["unchanged_marked"] < 0.01
    if row["car_points"]:  # a parked car in one query is not a change of the map
        assert row["car_marked"] < 0.1
    # The paper's gates on the same map and queries: no pair, nothing found.
    gates = one_set(DATA, "fountain-P11", work, 3, gates_config, reuse=True, subset=SUBSET)
    assert gates["pairs"] == 0 and gates["recall"] == 0.0
    # The same map as a model folder without a database (issue 33): init writes the database and
    # ties its own SIFT to COLMAP 3.8's keypoints by position; the poster is found as well.
    folder = one_set(DATA, "fountain-P11", work, 3, None, reuse=True, subset=SUBSET, variant="folder")
    print(folder)
    assert folder["localized"] == 2 and folder["vps_error_m"] < 0.1
    assert abs(folder["precision"] - row["precision"]) <= 0.03 and abs(folder["recall"] - row["recall"]) <= 0.03
    assert folder["unchanged_marked"] < 0.01
    shutil.rmtree(work / "fountain-P11", ignore_errors=True)
