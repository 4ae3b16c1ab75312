import json

import numpy as np
import pytest

from patchvote.bop.results import ResultRow, ResultsAppender, parse_result_name, read_results, write_results
from patchvote.errors import BopFormatError
from patchvote.geometry.rotations import axis_angle_to_matrix


def _rows(rng, scene, im, n, time):
    return [ResultRow(scene, im, int(rng.integers(1, 16)), float(rng.random()),
                      axis_angle_to_matrix(rng.normal(size=3)), rng.normal(0, 300, 3), time) for _ in range(n)]


def _same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert (x.scene_id, x.im_id, x.obj_id) == (y.scene_id, y.im_id, y.obj_id)
        assert x.score == pytest.approx(y.score, abs=1e-6) and x.time == pytest.approx(y.time, abs=1e-6)
        assert np.allclose(x.R, y.R, atol=1e-8) and np.allclose(x.t, y.t, atol=1e-6)


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    rows = _rows(rng, 2, 3, 4, 0.25) + _rows(rng, 2, 8, 2, 0.5)
    path = tmp_path / "3dpvnet_lmo-test.csv"
    write_results(path, rows)
    _same(read_results(path), rows)
    assert path.read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"


def test_name_rule(tmp_path):
    assert parse_result_name("3dpvnet_lmo-test.csv") == {"method": "3dpvnet", "dataset": "lmo", "split": "test"}
    for bad in ("3d_pvnet_lmo-test.csv", "3dpvnet-lmo-test.csv", "3dpvnet_lmo.csv", "3dpvnet_lmo-test.txt"):
        with pytest.raises(BopFormatError, match="METHOD_DATASET-SPLIT.csv"):
            write_results(tmp_path / bad, [])


def test_format_errors(tmp_path):
    path = tmp_path / "m_lmo-test.csv"
    header = "scene_id,im_id,obj_id,score,R,t,time\n"
    R = " ".join(["1", "0", "0", "0", "1", "0", "0", "0", "1"])
    cases = {
        f"2,3,1,0.5,{R},0 0 500\n": "expected 7 columns, got 6",
        f"2,3,1,0.5,{R},0 0,0.1\n": "line 2 column t.*expected 3 values",
        "2,3,1,0.5,1 0 0,0 0 500,0.1\n": "line 2 column R.*expected 9 values",
        f"2,x,1,0.5,{R},0 0 500,0.1\n": "line 2.*unparsable",
        f"2,3,1,0.5,{R},0 0 500,0.1\n2,3,5,0.5,{R},0 0 500,0.2\n": "field 'time'.*different times",
    }
    for body, message in cases.items():
        path.write_text(header + body)
        with pytest.raises(BopFormatError, match=message):
            read_results(path)
    path.write_text("scene,im\n")
    with pytest.raises(BopFormatError, match="line 1.*expected the header"):
        read_results(path)
    rows = _rows(np.random.default_rng(1), 2, 3, 2, 0.1)
    rows[1] = ResultRow(2, 3, 1, 0.3, np.eye(3), np.zeros(3), 0.2)
    with pytest.raises(BopFormatError, match="different times"):
        write_results(path, rows)


def test_appender_resume(tmp_path):
    rng = np.random.default_rng(2)
    path = tmp_path / "m_lmo-test.csv"
    a = ResultsAppender(path)
    first, second = _rows(rng, 2, 0, 3, 0.1), _rows(rng, 2, 1, 2, 0.2)
    a.append(2, 0, first)
    a.append(2, 1, second)
    # A run killed mid-image: rows of image 2 written, image not marked done, last line torn.
    partial = _rows(rng, 2, 2, 2, 0.3)
    with open(path, "a") as f:
        f.write(",".join(["2", "2", "1", "0.5", " ".join(["1"] * 9), "0 0 1", "0.3"]) + "\n")
        f.write("2,2,1,0.4,1 0 0")
    b = ResultsAppender(path)
    assert b.done == {(2, 0), (2, 1)}
    _same(read_results(path), first + second)
    b.append(2, 2, partial)
    c = ResultsAppender(path)
    assert c.done == {(2, 0), (2, 1), (2, 2)}
    _same(read_results(path), first + second + partial)  # no duplicates, nothing lost
    c.append(2, 3, [])
    assert (2, 3) in ResultsAppender(path).done


def test_appender_keeps_the_run_of_its_rows(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "m_lmo-test.csv"
    first = {"method": "m", "code": "a"}
    a = ResultsAppender(path, first)
    assert a.begun_with == first and json.loads(a.run_file.read_text()) == first
    assert ResultsAppender(path, {"method": "m", "code": "b"}).begun_with == {"method": "m", "code": "b"}  # nothing done yet
    a = ResultsAppender(path, first)
    a.append(2, 0, _rows(rng, 2, 0, 1, 0.1))
    later = ResultsAppender(path, {"method": "m", "code": "b"})
    assert later.begun_with == first and json.loads(later.run_file.read_text()) == first  # kept, not overwritten
    later.run_file.unlink()  # a file from before the record: its run is unknown
    assert ResultsAppender(path, first).begun_with is None
    later.run_file.write_text("{not json")
    with pytest.raises(BopFormatError, match=r"run\.json.*not JSON"):
        ResultsAppender(path, first)
