"""The 3DPVNet estimator end to end on synthetic frames, and its handling of bad input."""
from __future__ import annotations

import numpy as np
import pytest

from patchvote.bop.dataset import BopDataset
from patchvote.errors import ConfigError
from patchvote.estimate import EstimatorConfig, FrameContext, PatchVoteEstimator, Target, VoteConfig
from patchvote.pipeline import STAGES, Backend, Hypothesis, RefineConfig, Segment, SymmetryConfig
from patchvote.verify import VerifyConfig
from patchvote.pose_error import add_or_adi
from patchvote.segment.masks import object_cloud
from patchvote.voting import ClusterConfig


@pytest.fixture(scope="module")
def estimator(part_checkpoints):
    return PatchVoteEstimator.load(part_checkpoints)


def _visible(ds):
    for fr in ds.frames():
        for inst in fr.instances:
            if inst.info.visib_fract > 0.5:
                yield fr, inst


def _right_on_visible(estimator, part_scenes):
    """Each instance more than half visible estimated from its mask. Returns: the best estimate of each
    (None: none), how many lie within ADD < 0.1 d of the truth."""
    d = estimator.objects[1].info.diameter
    pts = estimator.objects[1].model.points
    best, right = [], 0
    for fr, inst in _visible(BopDataset(part_scenes)):
        est = estimator.estimate(fr.depth, fr.K, [Target(1, mask=inst.mask_visib)])
        best.append(est[0] if est else None)
        right += bool(est) and add_or_adi(est[0].R, est[0].t, inst.T_m2c[:3, :3], inst.T_m2c[:3, 3], pts, False) < 0.1 * d
    return best, right


def test_poses_are_right_for_most_visible_instances(estimator, part_scenes):
    best, right = _right_on_visible(estimator, part_scenes)
    for e in filter(None, best):
        # a mask's segment is not searched (``search.masks``)
        assert set(e.timings) == {"patches", "network", "clustering", *STAGES, "cloud"} - {"search"}
        assert 0 <= e.score <= 1
    assert len(best) >= 6
    # this small, mostly flat part trained for a few minutes: well above chance (which is ~0), not the
    # "large majority" asked of real models (tests/estimate/test_lm_models.py, -m slow). Trainings in
    # separate processes gave 5 to 8 of these 12 (and 28 of 36 on 36 targets).
    assert right >= 0.35 * len(best), f"{right}/{len(best)} poses within ADD < 0.1 d"


def test_the_classic_form_refines_the_clusters_by_icp_alone(estimator, part_checkpoints, part_scenes):
    """3dpvnet-classic: the paper's pipeline, no back-end stage; kept by ICP fitness, scored by it times
    the verification; on the same targets it finds right poses, and two distinct ones in a segment of
    two instances."""
    classic = PatchVoteEstimator.load(part_checkpoints, classic=True)
    assert classic.method == "3dpvnet-classic" and estimator.method == "3dpvnet"
    best, right = _right_on_visible(classic, part_scenes)
    assert all(best)  # a pose for every mask
    for e in best:
        assert set(e.timings) == {"patches", "network", "clustering", "icp", "verify", "cloud"} and 0 <= e.score <= 1
    assert right >= 0.25 * len(best), f"{right}/{len(best)}"
    ds = BopDataset(part_scenes)
    fr, inst = next(_visible(ds))  # its cloud before a depth image that lies behind it: the same pose, scored 0
    cloud, d = object_cloud(fr.depth, fr.K, inst.mask_visib), classic.objects[1].info.diameter
    seen, behind = (classic.estimate(depth, fr.K, [Target(1, cloud=cloud)])[0]
                    for depth in (fr.depth, np.where(fr.depth > 0, fr.depth + 0.3 * d, 0)))
    assert np.allclose(behind.T_m2c, seen.T_m2c) and behind.score < 0.1 * seen.score
    fr = next(f for f in ds.frames() if sum(i.info.visib_fract > 0.7 for i in f.instances) >= 2)
    both = [i for i in fr.instances if i.info.visib_fract > 0.7][:2]
    two = classic.estimate(fr.depth, fr.K, [Target(1, mask=both[0].mask_visib | both[1].mask_visib, max_instances=2)])
    assert len(two) == 2 and not classic.objects[1].model.same_instance(two[0].T_m2c, two[1].T_m2c)
    assert two[0].score >= two[1].score


def test_one_mask_holding_two_instances_gives_two_poses(estimator, part_scenes):
    ds = BopDataset(part_scenes)
    d = estimator.objects[1].info.diameter
    pts = estimator.objects[1].model.points
    counts, found = [], []
    for fr in ds.frames():
        both = [i for i in fr.instances if i.info.visib_fract > 0.7]
        if len(both) < 2:
            continue
        union = both[0].mask_visib | both[1].mask_visib
        est = estimator.estimate(fr.depth, fr.K, [Target(1, mask=union, max_instances=2)])
        assert len(est) <= 2
        hits = {j for e in est for j, inst in enumerate(both)
                if add_or_adi(e.R, e.t, inst.T_m2c[:3, :3], inst.T_m2c[:3, 3], pts, False) < 0.1 * d}
        counts.append(len(est))
        found.append(len(est) == 2 and hits == {0, 1})
    assert counts, "no frame shows both instances well"
    assert np.mean(np.array(counts) == 2) >= 0.8, counts  # two distinct poses come out of one segment
    assert any(found)  # and, at least once, they are the two instances


def test_bad_input_is_skipped_with_a_reason(estimator, part_scenes):
    fr = next(BopDataset(part_scenes).frames())
    mask = fr.instances[0].mask_visib
    tiny = np.zeros_like(mask)
    tiny[np.nonzero(mask)[0][0], np.nonzero(mask)[1][0]] = True
    cases = {
        "empty mask": (fr.depth, fr.K, [Target(1, mask=np.zeros_like(mask))]),
        "valid depth pixels": (fr.depth, fr.K, [Target(1, mask=tiny)]),
        "unknown object id 7": (fr.depth, fr.K, [Target(7, mask=mask)]),
        "no valid": (np.zeros_like(fr.depth), fr.K, [Target(1, mask=mask)]),
        "principal point": (fr.depth, fr.K * np.array([[1, 1, 10], [1, 1, 10], [1, 1, 1]]), [Target(1, mask=mask)]),
        "does not match": (fr.depth, fr.K, [Target(1, mask=mask[:100])]),
    }
    for reason, (depth, K, targets) in cases.items():
        assert estimator.estimate(depth, K, targets) == []
        assert len(estimator.skips) == 1 and reason in estimator.skips[0].reason, (reason, estimator.skips)
    nan = fr.depth.copy()
    nan[:] = np.nan
    assert estimator.estimate(nan, fr.K, [Target(1, mask=mask)]) == []
    # a bad target does not stop the others
    out = estimator.estimate(fr.depth, fr.K, [Target(7, mask=mask), Target(1, mask=mask)])
    assert len(out) == 1 and len(estimator.skips) == 1


def test_a_mask_of_something_larger_is_skipped_unless_no_mask_fits(estimator, part_scenes):
    fr = next(BopDataset(part_scenes).frames())
    mask = fr.instances[0].mask_visib
    everything = fr.depth > 0  # the table and the room: several times the part's size
    out = estimator.estimate(fr.depth, fr.K, [Target(1, mask=everything), Target(1, mask=mask)])
    assert len(out) == 1 and len(estimator.skips) == 1
    reason = estimator.skips[0].reason
    assert "too far for its model" in reason and "a mask of something else" in reason and "depth_scale" not in reason
    # alone, the misfit is taken for depth in other units than the model's: the frame is refused
    with pytest.raises(ConfigError, match=r"too far for its model\. Is depth_scale right"):
        estimator.estimate(fr.depth, fr.K, [Target(1, mask=everything)])
    with pytest.raises(ConfigError, match="too near"):
        estimator.estimate(fr.depth * 0.01, fr.K, [Target(1, mask=mask), Target(1, mask=mask)])


def test_patch_count_follows_the_segment_surface(estimator, part_scenes):
    from patchvote.estimate import VOXEL
    from patchvote.patches import occupied_voxels
    from patchvote.segment.masks import object_cloud

    o = estimator.objects[1]
    m, size = o.cfg.patch.patches, VOXEL * o.cfg.patch.radius * o.info.diameter
    # a well visible instance shows about the surface of one typical view
    fr, inst = max(_visible(BopDataset(part_scenes)), key=lambda f_i: f_i[1].info.visib_fract)
    shown = occupied_voxels(object_cloud(fr.depth, fr.K, inst.mask_visib, 50), size) / o.view_voxels
    assert 0.5 <= shown <= 1.5, shown
    # the whole model is two views; three copies of it, six: the patch count follows the surface
    whole = o.model.cloud.points
    copies = np.concatenate([whole + [dx, 0.0, 0.0] for dx in (0.0, 3 * o.info.diameter, 6 * o.info.diameter)])
    one, three = estimator.patch_count(o, whole, 2), estimator.patch_count(o, copies, 6)
    assert 1.7 * m <= one <= 2.3 * m, (one, m)
    assert 2.8 <= three / one <= 3.2, (one, three)
    assert estimator.patch_count(o, copies, 1) == round(estimator.config.votes.max_patch_factor * m)  # capped per instance
    assert estimator.patch_count(o, whole[:50], 1) == m  # at least m


def test_votes_carry_each_patch_hypotheses_and_weights(estimator, part_scenes):
    fr, inst = next(_visible(BopDataset(part_scenes)))
    from patchvote.segment.masks import object_cloud

    cloud = object_cloud(fr.depth, fr.K, inst.mask_visib, 50)
    M = estimator.objects[1].cfg.net.hypotheses
    patches, P, w = estimator.vote(1, cloud)
    assert P.shape == (len(patches) * M, 4, 4) and w.shape == (len(P),)
    np.testing.assert_allclose(w.reshape(-1, M).sum(1), 1.0, atol=1e-9)
    top = PatchVoteEstimator(estimator.objects, EstimatorConfig(votes=VoteConfig(per_patch=1)))
    _, P1, w1 = top.vote(1, cloud)
    assert len(P1) == len(patches) and np.all(w1 == 1.0)
    # the single vote kept is the most confident of the patch's M
    best = w.reshape(-1, M).argmax(1)
    np.testing.assert_allclose(P1, P.reshape(-1, M, 4, 4)[np.arange(len(patches)), best], atol=1e-9)


def test_votes_that_agree_on_no_pose_are_a_skip(estimator, part_scenes):
    fr, inst = next(_visible(BopDataset(part_scenes)))
    strict = PatchVoteEstimator(estimator.objects, EstimatorConfig(cluster=ClusterConfig(min_votes=10_000)))
    assert strict.estimate(fr.depth, fr.K, [Target(1, mask=inst.mask_visib)]) == []
    assert len(strict.skips) == 1 and "formed no cluster" in strict.skips[0].reason


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2"])
def test_target_refuses_a_bad_instance_count(bad):
    with pytest.raises(ConfigError, match="max_instances: expected an integer of at least 1"):
        Target(1, cloud=np.zeros((100, 3)), max_instances=bad)


def test_a_pose_upside_down_is_turned_back_by_the_near_symmetries(estimator, part_scenes, monkeypatch):
    """Every vote says the instance is upside down (its pose composed with the part's best
    near-symmetry): ICP alone keeps that pose; with the near-symmetries tried, the truth wins."""
    fr, inst = max(_visible(BopDataset(part_scenes)), key=lambda f_i: f_i[1].info.visib_fract)
    o = estimator.objects[1]
    near = o.model.near_symmetries
    assert len(near) > 0
    wrong = inst.T_m2c @ near[0]
    errors = {}
    for n in (0, len(near)):
        est = PatchVoteEstimator(estimator.objects, EstimatorConfig(symmetries=SymmetryConfig(enabled=n > 0)))

        def vote(obj_id, cloud, max_instances=1, timings=None, whole_scene=False, est=est):
            patches, P, w = PatchVoteEstimator.vote(est, obj_id, cloud, max_instances, timings, whole_scene)
            return patches, np.repeat(wrong[None], len(P), axis=0), w

        monkeypatch.setattr(est, "vote", vote)
        e = est.estimate(fr.depth, fr.K, [Target(1, mask=inst.mask_visib)])[0]
        errors[n] = add_or_adi(e.R, e.t, inst.T_m2c[:3, :3], inst.T_m2c[:3, 3], o.model.points, False) / o.info.diameter
    assert errors[0] > 0.1 and errors[len(near)] < 0.1, errors


def test_an_object_is_estimated_alike_whatever_is_loaded_beside_it(part_models, tmp_path):
    """The model samples an object's ICP and scores use depend on that object alone: loading object
    2 first does not change object 1's (its estimates would otherwise change with the catalogue)."""
    from patchvote.bop.io import load_models_info
    from patchvote.train.loop import train
    from tests.tiny import tiny

    info = load_models_info(part_models / "models_info.json")[1]
    for obj_id in (1, 2):
        train(part_models / "obj_000001.ply", obj_id, info, tmp_path, tiny(train={"epochs": 1}), progress=False)
    alone = PatchVoteEstimator.load(tmp_path, [1]).objects[1]
    beside = PatchVoteEstimator.load(tmp_path, [2, 1]).objects[1]
    np.testing.assert_array_equal(alone.model.cloud.points, beside.model.cloud.points)
    np.testing.assert_array_equal(alone.model.near_symmetries, beside.model.near_symmetries)


def _view(o, truth, rng):
    """The half of the model the camera sees at ``truth``, with a little noise: (S, 3) mm."""
    from patchvote.geometry.se3 import transform_points

    facing = o.model.normals[:, 2] < 0
    noise = rng.normal(0, 0.002 * o.info.diameter, (int(facing.sum()), 3))
    return transform_points(truth, o.model.cloud.points[facing] + noise)


FAR_OCCLUDER = FrameContext(np.ones((480, 640)), np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]))  # in front of all
# Against FAR_OCCLUDER the depth consistency is neutral (1: everything occluded), so a back-end scoring with
# it shows the segment's soft fit alone (the verification would reject every pose: nothing seen agrees).
SEGMENT_ONLY = Backend(EstimatorConfig(verify=VerifyConfig(enabled=False)))


def test_the_soft_fit_prefers_the_pose_closest_to_the_segment(estimator):
    """Two poses 0.015 d apart both hold every segment point within ICP's last distance (0.025 d), so the
    share of inliers cannot tell them apart; the soft fit (``refine.fit_tolerance``) ranks the truth first."""
    from patchvote.geometry.se3 import make_T

    o = estimator.objects[1]
    d = o.info.diameter
    truth = make_T(np.eye(3), np.array([0.0, 0.0, 8 * d]))
    segment = Segment(_view(o, truth, np.random.default_rng(0)), 1, FAR_OCCLUDER, d)
    shifted = truth @ make_T(np.eye(3), np.array([0.0, 0.0, 0.015 * d]))
    for tolerance, prefers_truth in ((0.0, False), (0.025, True)):
        s_truth, s_shifted = SEGMENT_ONLY.score(o.model, np.array([truth, shifted]), np.ones(2), segment, tolerance)
        assert (s_truth > s_shifted + 0.05) if prefers_truth else (s_truth == s_shifted == 1.0), (tolerance, s_truth, s_shifted)


def test_alternatives_are_the_hypotheses_that_explain_the_same_points(estimator):
    """A pose slid 0.3 d along the part's long side explains the same segment points as the chosen
    one and is refined beside it, though the two models overlap little; a pose 3 d away (another
    instance) and one 0.01 d away (the same pose) are not."""
    from patchvote.geometry.se3 import make_T, transform_points

    o = estimator.objects[1]
    m, d = o.model, o.info.diameter
    chosen = make_T(np.eye(3), np.array([0.0, 0.0, 8 * d]))
    long_side = np.linalg.svd(m.points - m.points.mean(axis=0), full_matrices=False)[2][0]

    def moved(dist):
        return chosen @ make_T(np.eye(3), dist * d * long_side)

    slid, far, same = moved(0.3), moved(3.0), moved(0.01)
    on_both = m.inliers(transform_points(chosen, m.cloud.points), np.stack([chosen, slid])).all(axis=0)
    check = transform_points(chosen, m.cloud.points[on_both])
    assert len(check) > 100
    hyps = [Hypothesis(far, 0.9, 10), Hypothesis(same, 0.8, 10), Hypothesis(slid, 0.7, 10)]
    below = estimator.config.refine.below
    taken = estimator.backend.alternatives(m, hyps, [Hypothesis(chosen, below - 0.1, 10)], check)  # 3 poses: room for all
    assert len(taken) == 2 and taken[0].T_m2c is chosen and taken[1].T_m2c is slid
    assert not m.same_instance(chosen, slid)  # what the models' overlap alone would say
    # a chosen pose that scores refine.below or more is refined alone
    [alone] = estimator.backend.alternatives(m, hyps, [Hypothesis(chosen, below, 10)], check)
    assert alone.T_m2c is chosen


def test_the_near_symmetries_are_tried_only_on_a_best_hypothesis_that_scores_low(estimator):
    """Each instance's best coarse hypothesis that scores below ``symmetries.below`` gets one more
    hypothesis per near-symmetry; one that scores that or more, none."""
    from patchvote.geometry.se3 import make_T

    o = estimator.objects[1]
    d = o.info.diameter
    truth = make_T(np.eye(3), np.array([0.0, 0.0, 8 * d]))
    segment = Segment(_view(o, truth, np.random.default_rng(0)), 1, FAR_OCCLUDER, d)
    below, near = estimator.config.symmetries.below, len(o.model.near_symmetries)
    assert near > 0
    for score, added in ((below - 0.1, near), (below, 0)):
        out = SEGMENT_ONLY.symmetries(o.model, [Hypothesis(truth, score, 1)], segment)
        assert len(out) == 1 + added, (score, len(out))
    for section in (SymmetryConfig, RefineConfig):
        with pytest.raises(ConfigError, match=r"\.below: expected a score in \[0, 1\], got 1.5"):
            section(below=1.5)


def test_the_search_starts_are_random_moves_about_the_points_each_pose_explains(estimator):
    """``search.starts`` moves of each refined pose, turned about the centroid of the check points it
    explains (RMS ``search.angle``) and shifted (RMS ``search.shift`` x D); none with ``search.starts`` 0."""
    import dataclasses

    from patchvote.geometry.rotations import rotation_angle
    from patchvote.geometry.se3 import invert, make_T, transform_points
    from patchvote.pipeline import Backend

    o, cfg = estimator.objects[1], estimator.config.search
    m, d = o.model, o.info.diameter
    pose = make_T(np.eye(3), np.array([0.0, 0.0, 8 * d]))
    elsewhere = transform_points(make_T(np.eye(3), np.array([3 * d, 0.0, 8 * d])), m.cloud.points[::10])
    mine = transform_points(pose, m.cloud.points[::10])
    starts = estimator.backend.search_starts(m, [Hypothesis(pose, 0.6, 7), Hypothesis(pose, 0.5, 7)],
                                             np.concatenate([mine, elsewhere]), np.random.default_rng(0))
    assert len(starts) == 2 * cfg.starts and {s.support for s in starts} == {7}
    moves = np.array([s.T_m2c @ invert(pose) for s in starts])
    pivot = mine.mean(axis=0)
    rms_angle = np.degrees(np.sqrt(np.mean(rotation_angle(moves[:, :3, :3]) ** 2)))
    rms_shift = np.sqrt(np.mean(np.sum((transform_points(moves, pivot[None])[:, 0] - pivot) ** 2, axis=-1))) / d
    assert 0.75 * cfg.angle < rms_angle < 1.25 * cfg.angle, rms_angle
    assert 0.6 * cfg.shift < rms_shift < 1.4 * cfg.shift, rms_shift
    off = Backend(dataclasses.replace(estimator.config, search=dataclasses.replace(cfg, starts=0)))
    assert off.search_starts(m, [Hypothesis(pose, 0.6, 7)], mine, np.random.default_rng(0)) == []


def test_the_search_recovers_a_pose_icp_alone_does_not(estimator):
    """From the truth turned 45-60° about the segment's centroid, the full ICP stops 0.1 d or more off
    and scores below ``search.below``; the search around where it stopped finds the truth and scores it
    higher."""
    from patchvote.geometry.rotations import axis_angle_to_matrix
    from patchvote.geometry.se3 import make_T

    o = estimator.objects[1]
    d = o.info.diameter
    truth = make_T(np.eye(3), np.array([0.0, 0.0, 8 * d]))
    segment = Segment(_view(o, truth, np.random.default_rng(0)), 1, FAR_OCCLUDER, d)
    centre = segment.cloud.mean(axis=0)
    backend = SEGMENT_ONLY

    def error(T):
        return add_or_adi(T[:3, :3], T[:3, 3], truth[:3, :3], truth[:3, 3], o.model.points, False) / d

    for angle, axis in ((45, 0), (45, 1), (60, 0), (60, 1)):
        R = axis_angle_to_matrix(np.radians(angle) * np.eye(3)[axis])
        [icp] = backend.refined(o.model, [Hypothesis(make_T(R, centre - R @ centre) @ truth, 0.0, 1)], segment)
        starts = backend.search_starts(o.model, [icp], segment.check, np.random.default_rng(0))
        best = max(backend.refined(o.model, starts, segment), key=lambda h: h.score)
        assert error(icp.T_m2c) > 0.1 and icp.score < estimator.config.search.below, (angle, axis, error(icp.T_m2c), icp.score)
        assert error(best.T_m2c) < 0.05 and best.score > icp.score, (angle, axis, error(best.T_m2c), best.score)


def test_every_stage_can_be_switched_off_and_is_traced(estimator, part_scenes):
    """Each back-end stage switched off is neither run nor timed; the trace hook sees the stages that ran,
    in order; the last one's output is what the estimator returns. A mask's segment is searched only with
    ``search.masks``."""
    import dataclasses

    fr, inst = next(_visible(BopDataset(part_scenes)))
    seen = []
    est = PatchVoteEstimator(estimator.objects, estimator.config, trace=lambda stage, hyps, seg: seen.append(stage))
    [e] = est.estimate(fr.depth, fr.K, [Target(1, mask=inst.mask_visib)])
    assert seen == [s for s in STAGES if s != "search"] and "search" not in e.timings
    searched = dataclasses.replace(estimator.config, search=dataclasses.replace(estimator.config.search, masks=True))
    for off in ("rank", "coarse", "symmetries", "refine", "search"):
        cfg = dataclasses.replace(searched, **{off: dataclasses.replace(getattr(searched, off), enabled=False)})
        seen = []
        est = PatchVoteEstimator(estimator.objects, cfg, trace=lambda stage, hyps, seg: seen.append((stage, hyps)))
        [e] = est.estimate(fr.depth, fr.K, [Target(1, mask=inst.mask_visib)])
        assert [s for s, _ in seen] == [s for s in STAGES if s != off], off
        assert off not in e.timings and set(STAGES) - {off} <= set(e.timings)
        assert np.array_equal(seen[-1][1][0].T_m2c, e.T_m2c)
