"""The demo in a reduced configuration: every stage runs, the report and the summary are produced, and
a second run reuses what the first one made."""
from __future__ import annotations

import re

from rerun.chunk import RrdReader

from patchvote.demo import BAG_TOPICS, DemoConfig, run_demo
from patchvote.rosbag import BagFrames
from tests.tiny import TINY

SMALL = DemoConfig(scenes=1, images=2, pictures=2, training={**TINY, "data": {"views": 8}, "train": {"epochs": 2}})


def test_demo_end_to_end_and_rerun(tmp_path, capsys):
    report = run_demo(tmp_path / "demo", SMALL)
    out = capsys.readouterr().out
    assert report == tmp_path / "demo" / "report.html" and report.exists()
    text = report.read_text()
    for method in ("3dpvnet", "ppf"):
        assert re.search(rf"^{method}\s+\d+\.\d%\s+\d+\.\d%\s+\d+$", out, re.M), out
        assert f"<td>{method}</td>" in text
    imgs = re.findall(r"<img src='([^']+)'", text)
    assert len(imgs) >= 3 and all((tmp_path / "demo" / i).exists() for i in imgs)
    assert "votes.png" in imgs
    assert "open " in out
    # the frames to try estimate-bag on, and the overlays in 3D
    frames = BagFrames(tmp_path / "demo" / "bag", BAG_TOPICS)
    assert len(frames) == SMALL.images and frames.unpaired == 0
    links = re.findall(r"<a href='([^']+\.rrd)'>", text)
    assert links == ["show-3dpvnet.rrd"]
    entities = {c.entity_path for c in RrdReader(tmp_path / "demo" / links[0]).stream().to_chunks()}
    assert {"/world/scene", "/overlay"} <= entities
    assert any(re.fullmatch(r"/world/estimates/0_obj_\d{6}/mesh", x) for x in entities), entities
    # a re-run trains nothing and estimates no image again
    kept = [tmp_path / "demo" / "checkpoints" / "obj_000001" / "weights.safetensors",
            tmp_path / "demo" / "results" / "3dpvnet_demo-test.csv", tmp_path / "demo" / "test-data" / "camera.json",
            tmp_path / "demo" / "bag" / "metadata.yaml"]
    before = [p.stat().st_mtime_ns for p in kept]
    run_demo(tmp_path / "demo", SMALL)
    assert [p.stat().st_mtime_ns for p in kept] == before
