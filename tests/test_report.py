"""colmap-cd report: the HTML report, rendered in a real browser (Debian's headless Chromium)."""

import json
import re
import shutil
import subprocess

import cv2
import pytest

from colmap_cd.cli import main
from colmap_cd.tools.localize import LocalizeOptions, localize


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _chromium(*args) -> str:
    browser = shutil.which("chromium")
    assert browser, "chromium is missing: 'make install' installs it"
    proc = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                           "--virtual-time-budget=10000", *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


@pytest.fixture(scope="module")
def localization_results(propagated_street, street, tmp_path_factory):
    out = tmp_path_factory.mktemp("loc") / "results_full.txt"
    loc = street / "localization"
    localize(propagated_street.sparse, propagated_street.database, loc / "images", loc / "intrinsics.txt", out,
             LocalizeOptions(progress=False))
    return out


def test_report_pages_load_every_image_in_chromium(propagated_street, street, localization_results, tmp_path,
                                                   capsys):
    out = tmp_path / "report"
    code, text, err = _run(capsys, "report", propagated_street.root, "--out", out, "--gt", street / "gt",
                           "--localization", f"full map={localization_results}",
                           "--localization-gt", street / "localization" / "poses_true.txt",
                           "--per-page", 60, "--quiet")
    assert code == 0, err
    pages = sorted(p.name for p in out.glob("*.html"))
    assert "index.html" in pages and "pairs-001.html" in pages and "masters-001.html" in pages
    assert f"{len(pages)} pages" in text
    for page in pages:
        dom = _chromium("--dump-dom", (out / page).as_uri())
        body = re.search(r"<body[^>]*>", dom).group(0)
        total = int(re.search(r'data-images-total="(\d+)"', body).group(1))
        loaded = int(re.search(r'data-images-loaded="(\d+)"', body).group(1))
        assert total > 0 and loaded == total, (page, loaded, total)
        if page == "index.html":
            for heading in ("Results", "Stages", "Change masks against ground truth",
                            "Changed 3D points against ground truth", "Localisation", "Map view", "Top view"):
                assert f"<h2>{heading}" in dom, heading
            assert "full map" in dom and dom.count("<table") >= 6
            # The map view drew (nearly) every 3D point of the map, from data inside the page.
            drawn = int(re.search(r'data-map-points="(\d+)"', body).group(1))
            view = json.loads(re.search(r'<script type="?application/json"? id="?mapdata"?>(.*?)</script>',
                                        (out / page).read_text(), re.S).group(1))
            assert 0.9 * len(view["points"]) <= drawn <= len(view["points"]) and drawn > 1000
            assert {s for *_, s, _, _, _, _ in view["points"]} >= {-1, 0, 1}
            # A click on a map camera lists its pairs: each link is a pair's block on its page.
            links = [link for camera in view["cameras"] for _, link in camera[6]]
            assert links and len(view["queries"]) == 186
            for link in links[::25]:
                target, anchor = link.split("#")
                assert f"id={anchor}>" in (out / target).read_text(), link
    shot = tmp_path / "index.png"
    _chromium("--window-size=1200,2000", f"--screenshot={shot}", (out / "index.html").as_uri())
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (2000, 1200) and image.std() > 10  # not a blank page


def test_report_bad_input_is_one_line_exit_2(propagated_street, street, tmp_path, capsys):
    out = tmp_path / "report"
    out.mkdir()
    (out / "index.html").write_text("an earlier report")
    cases = {
        "exists": (["--out", out], "exists already (pass --overwrite"),
        "no gt": (["--out", tmp_path / "r2", "--gt", tmp_path / "nope"], "no such ground-truth file or folder"),
        "bad localisation": (["--out", tmp_path / "r3", "--localization", "results.txt"], "expected LABEL=RESULTS"),
        "localisation without truth": (["--out", tmp_path / "r4", "--localization", f"a={street / 'summary.json'}"],
                                       "needs --localization-gt"),
    }
    for case, (argv, message) in cases.items():
        code, _, err = _run(capsys, "report", propagated_street.root, *argv, "--quiet")
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, (case, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]
    assert [p.name for p in out.iterdir()] == ["index.html"]
