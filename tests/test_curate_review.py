"""Review pages and apply-review: the HTML and the decisions without a browser, then the page as a reviewer
uses it, in headless Chromium (skipped where none is installed)."""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from test_curate_vlm import write_walk

from urbannav_jax.curate import review as rv

LABELS = {"0019": [{"prompt": "Walk to the blue kiosk on your right.", "bbox": [88.0, 36.0, 104.0, 58.5],
                    "distance": 9.8},
                   {"prompt": "Head for the red <post> box & stop.", "bbox": [10.0, 20.0, 30.0, 60.0],
                    "distance": 7.0}],
          "0023": [{"prompt": "Go to the bench under the tree.", "bbox": [50.0, 40.0, 90.0, 80.0], "distance": 5.6}]}


@pytest.fixture()
def data(tmp_path):
    data = tmp_path / "data"
    write_walk(data / "walk_0000")
    (data / "walk_0000" / "label.json").write_text(json.dumps(LABELS))
    write_walk(data / "walk_0001", seed=1)  # no label.json: not reviewed
    return data


def _decisions(path: Path, *items: tuple) -> Path:
    path.write_text(json.dumps({"schema": rv.DECISIONS_SCHEMA, "decisions": [
        {"traj": t, "goal": g, "index": i, "prompt": p, "decision": d} for t, g, i, p, d in items]}))
    return path


def test_pages_show_frames_boxes_instructions_and_the_path(data, tmp_path):
    pages = rv.write_review(data, tmp_path / "html")
    assert [p.name for p in pages] == ["walk_0000.html"]
    page = pages[0].read_text()
    index = (tmp_path / "html" / "index.html").read_text()
    assert 'href="walk_0000.html"' in index and "<td>2</td><td>3</td>" in index
    assert page.count('class="entry"') == 3 and page.count('<rect class="box"') == 3
    assert 'src="../data/walk_0000/0019.jpg"' in page and 'viewBox="0 0 160 90"' in page
    assert html.escape("Head for the red <post> box & stop.") in page  # escaped, not markup
    assert '<polyline points="' in page and page.count('<circle class="goal"') == 2
    assert 'x="88.0" y="36.0" width="16.0" height="22.5"' in page
    assert "a.download = 'decisions-' + TRAJ + '.json'" in page and "new Blob(" in page


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_review_replaces_only_an_earlier_review_and_a_failure_midway_leaves_it_whole(data, tmp_path):
    out = tmp_path / "html"
    rv.write_review(data, out)
    first = _tree(out)
    assert sorted(first) == ["index.html", "review.json", "walk_0000.html"]
    # a second trajectory whose label.json is damaged: the run fails on it, after the first page
    write_walk(data / "walk_0002", seed=2)
    (data / "walk_0002" / "label.json").write_text("{not json")
    with pytest.raises(Exception, match="walk_0002"):
        rv.write_review(data, out)
    assert _tree(out) == first and not [p for p in tmp_path.iterdir() if p.name.startswith(".html.")]
    (data / "walk_0002" / "label.json").unlink()
    assert [p.name for p in rv.write_review(data, out)] == ["walk_0000.html"]  # an earlier review is replaced

    site = tmp_path / "site"
    site.mkdir()
    (site / "index.html").write_text("<p>my own page</p>")
    with pytest.raises(rv.ReviewError, match=r"^--out .*site: exists, is not empty and is not a review; refusing"):
        rv.main([str(data), "--out", str(site)])
    assert _tree(site) == {"index.html": b"<p>my own page</p>"}
    with pytest.raises(rv.ReviewError, match=r"^--out .*walk_0000.*: exists, is not empty and is not a review"):
        rv.main([str(data), "--out", str(data / "walk_0000")])  # the data itself is never replaced
    (tmp_path / "afile").write_text("x")
    with pytest.raises(rv.ReviewError, match="afile: is a file; expected an output directory"):
        rv.main([str(data), "--out", str(tmp_path / "afile")])
    ids = tmp_path / "ids.txt"
    ids.write_bytes(b"walk_0000\n\xff\xfe\n")
    with pytest.raises(rv.ReviewError, match="ids.txt: id list is not UTF-8 text"):
        rv.main([str(data), "--out", str(tmp_path / "new"), "--ids", str(ids)])
    assert not (tmp_path / "new").exists()


def test_apply_review_drops_rejected_entries_and_empty_goals(data, tmp_path):
    first = LABELS["0019"][0]["prompt"]
    decisions = _decisions(tmp_path / "d.json", ("walk_0000", "0019", 0, first, "accept"),
                           ("walk_0000", "0023", 0, LABELS["0023"][0]["prompt"], "reject"),
                           ("walk_0000", "0019", 1, LABELS["0019"][1]["prompt"], "reject"))
    assert rv.apply_main([str(data), str(decisions)]) == 0
    assert json.loads((data / "walk_0000" / "label.json").read_text()) == {"0019": [LABELS["0019"][0]]}


def test_a_decisions_file_naming_unknown_things_changes_nothing(data, tmp_path):
    label = data / "walk_0000" / "label.json"
    before = label.read_bytes()
    p = LABELS["0019"][0]["prompt"]
    cases = [(("nope_0000", "0019", 0, p, "reject"), "trajectory 'nope_0000' is not in"),
             (("walk_0000", "0020", 0, p, "reject"), "has no goal '0020'"),
             (("walk_0000", "0019", 5, p, "reject"), "has no entry 5 \\(2 entries\\)"),
             (("walk_0000", "0019", 0, "another text", "reject"), "not the reviewed 'another text'"),
             (("walk_0001", "0019", 0, p, "reject"), "walk_0001/label.json: no label.json")]
    for item, message in cases:
        good = ("walk_0000", "0023", 0, LABELS["0023"][0]["prompt"], "reject")  # valid, listed first
        with pytest.raises(rv.ReviewError, match=message):
            rv.apply_main([str(data), str(_decisions(tmp_path / "d.json", good, item))])
        assert label.read_bytes() == before
    (tmp_path / "bad.json").write_text('{"schema": "urbannav-review/1", "decisions": [{"traj": "walk_0000"}]}')
    with pytest.raises(rv.ReviewError, match=r"bad.json: decisions\[0\]: expected traj"):
        rv.apply_main([str(data), str(tmp_path / "bad.json")])
    with pytest.raises(rv.ReviewError, match="no such decisions file"):
        rv.apply_main([str(data), str(tmp_path / "missing.json")])
    with pytest.raises(rv.ReviewError, match="not a directory"):
        rv.main([str(tmp_path / "missing"), "--out", str(tmp_path / "h")])


def _chromium() -> str | None:
    return next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)


@pytest.mark.skipif(_chromium() is None, reason="no chromium installed (apt-get install chromium)")
def test_a_reviewer_clicks_in_headless_chromium_and_the_decisions_apply(data, tmp_path):
    """The page's own buttons and decisions code, run by a browser: #selftest accepts entry 0 of the first goal
    and rejects entry 1; the JSON it builds is what "save decisions" downloads."""
    page = rv.write_review(data, tmp_path / "html")[0]
    browser = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files",
               f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run(browser + ["--dump-dom", page.as_uri() + "#selftest"], capture_output=True, text=True,
                         timeout=120).stdout
    found = re.search(r'<pre id="selftest">(.*?)</pre>', dom, re.DOTALL)
    assert found, dom[-2000:]
    saved = json.loads(html.unescape(found.group(1)))
    assert saved == {"schema": rv.DECISIONS_SCHEMA, "decisions": [
        {"traj": "walk_0000", "goal": "0019", "index": 0, "prompt": LABELS["0019"][0]["prompt"], "decision": "accept"},
        {"traj": "walk_0000", "goal": "0019", "index": 1, "prompt": LABELS["0019"][1]["prompt"], "decision": "reject"}]}
    (tmp_path / "decisions.json").write_text(json.dumps(saved))
    assert rv.apply_main([str(data), str(tmp_path / "decisions.json")]) == 0
    assert json.loads((data / "walk_0000" / "label.json").read_text()) == {
        "0019": [LABELS["0019"][0]], "0023": LABELS["0023"]}
    shot = tmp_path / "review.png"
    subprocess.run(browser + [f"--screenshot={shot}", "--window-size=1000,900", page.as_uri() + "#selftest"],
                   capture_output=True, timeout=120)
    assert shot.is_file() and shot.stat().st_size > 10_000
