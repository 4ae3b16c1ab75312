import cv2

from patchvote import cli
from patchvote.bop.dataset import BopDataset


def test_demo_runs_end_to_end(tmp_path, capsys):
    assert cli.main(["demo", "--out", str(tmp_path / "demo")]) == 0
    png = capsys.readouterr().out.strip().splitlines()[-1]
    img = cv2.imread(png)
    assert img.shape == (4 * 480, 3 * 640, 3) and img.std() > 20
    ds = BopDataset(tmp_path / "demo" / "synth")
    assert ds.scene_ids() == [0, 1] and len(ds.test_targets()) > 0
    frame = ds.frame(1, 2)
    assert (frame.depth == 0).mean() > 0.001  # sensor noise removed some pixels
    assert any(i.info.visib_fract < 0.9 for f in ds.frames(load_rgb=False) for i in f.instances)  # occlusion
