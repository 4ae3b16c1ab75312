"""``patchvote estimate`` over a dataset: results CSV, resumption, parallel workers, Ray."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from patchvote.bop.results import read_results
from patchvote.errors import CheckpointError, ConfigError
from patchvote.runner import MethodSpec, estimate_dataset


def _rows(path):
    return sorted((r.scene_id, r.im_id, r.obj_id, round(r.score, 4)) for r in read_results(path))


def test_results_resume_and_workers_agree(part_checkpoints, part_scenes, tmp_path):
    spec = MethodSpec("3dpvnet", str(part_checkpoints))
    one = tmp_path / "3dpvnet_part-test.csv"
    s = estimate_dataset(part_scenes, spec, "gt", one, progress=False)
    assert s.images == 6 and s.estimates >= 6
    times = {}
    for r in read_results(one):
        assert times.setdefault((r.scene_id, r.im_id), r.time) == r.time
    again = estimate_dataset(part_scenes, spec, "gt", one, progress=False)
    assert again.images == 0 and again.skipped_images == 6
    # a run cut short keeps whole images only; the re-run completes it without duplicates
    lines = one.read_text().splitlines()
    cut = tmp_path / "cut" / "3dpvnet_part-test.csv"
    cut.parent.mkdir()
    cut.write_text("\n".join(lines[:3]) + "\n" + lines[3][:20])
    (cut.parent / (cut.name + ".done")).write_text("0 0\n")
    estimate_dataset(part_scenes, spec, "gt", cut, progress=False)
    kept = lambda path: [r for r in _rows(path) if r[:2] == (0, 0)]  # noqa: E731
    assert kept(cut) == kept(one) and len(kept(one)) > 0  # the whole image kept as it was
    _agree(one, cut)
    # two worker processes likewise
    two = tmp_path / "w2" / "3dpvnet_part-test.csv"
    estimate_dataset(part_scenes, spec, "gt", two, workers=2, progress=False)
    _agree(one, two)


def _agree(path_a, path_b):
    """The same images and objects, each once; the same poses up to floating-point differences (thread
    scheduling in ICP's reductions, other processes), which can tip an ambiguous vote clustering."""
    a, b = read_results(path_a), read_results(path_b)
    assert sorted(r[:3] for r in _rows(path_b)) == sorted(r[:3] for r in _rows(path_a))
    same = [min(np.linalg.norm(x.t - y.t) for y in b if y.im_id == x.im_id and y.scene_id == x.scene_id) < 5.0 for x in a]
    assert np.mean(same) >= 0.75


@pytest.mark.slow  # a local Ray cluster takes its time to start on two cores (about 100 s)
def test_ray_local_cluster(part_checkpoints, part_scenes, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "3dpvnet_part-test.csv"
    code = ("from patchvote.runner import MethodSpec, estimate_dataset; import sys; "
            f"s = estimate_dataset({str(part_scenes)!r}, MethodSpec('3dpvnet', {str(part_checkpoints)!r}), 'gt', "
            f"{str(out)!r}, workers=2, ray_address='local', progress=False); print(s.images)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().splitlines()[-1] == "6"
    assert len(read_results(out)) >= 6


def test_cli_estimate_and_errors(part_checkpoints, part_scenes, tmp_path):
    out = tmp_path / "3dpvnet_part-test.csv"
    cli = [sys.executable, "-m", "patchvote", "estimate", "--dataset", str(part_scenes), "--quiet"]
    ok = subprocess.run(cli + ["--checkpoints", str(part_checkpoints), "--out", str(out)], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert "6 images estimated" in ok.stdout
    bad = subprocess.run(cli + ["--checkpoints", str(part_checkpoints), "--out", str(tmp_path / "bad.csv")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "METHOD_DATASET-SPLIT.csv" in bad.stderr and "Traceback" not in bad.stderr
    nock = subprocess.run(cli + ["--checkpoints", str(tmp_path / "none"), "--out", str(tmp_path / "x_part-test.csv")],
                          capture_output=True, text=True)
    assert nock.returncode == 2 and "no checkpoint folders" in nock.stderr
    with pytest.raises(ConfigError, match="--masks"):
        estimate_dataset(part_scenes, MethodSpec("3dpvnet", str(part_checkpoints)), "nonsense", tmp_path / "y_part-test.csv")


def test_estimate_refuses_another_model(part_checkpoints, part_scenes, tmp_path):
    import shutil

    import trimesh

    spec = MethodSpec("3dpvnet", str(part_checkpoints))
    resaved = tmp_path / "resaved"  # the same part written again: other bytes, same geometry -> accepted
    shutil.copytree(part_scenes, resaved)
    model = resaved / "models" / "obj_000001.ply"
    trimesh.load(model).export(model, encoding="ascii")
    assert estimate_dataset(resaved, spec, "gt", tmp_path / "a_part-test.csv", progress=False).images == 6
    other = tmp_path / "other"  # another object under the same id -> refused before anything is written
    shutil.copytree(part_scenes, other)
    trimesh.creation.box(extents=(50, 60, 70)).export(other / "models" / "obj_000001.ply")
    out = tmp_path / "b_part-test.csv"
    with pytest.raises(CheckpointError, match="trained on another model"):
        estimate_dataset(other, spec, "gt", out, progress=False)
    assert not out.exists()


def test_the_classic_forms_refuse_the_back_ends_settings():
    from patchvote.runner import method_config

    for method in ("3dpvnet-classic", "ppf", "fpfh"):
        with pytest.raises(ConfigError, match=f"the classic {method} has no back-end stages"):
            method_config(method, ("search.enabled=false",))
    assert method_config("3dpvnet-classic", ("cluster.K=32",)).cluster.K == 32  # the generator's own settings stay
    assert not method_config("3dpvnet", ("search.enabled=false",)).search.enabled
