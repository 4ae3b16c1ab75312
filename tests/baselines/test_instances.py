"""Several instances in one segment: each is scored on the points the others do not explain
(``pipeline.instance_scores``), in the classic forms and through the back-end."""
import pytest

from patchvote.baselines import FPFHConfig, FPFHEstimator, PPFConfig, PPFEstimator
from patchvote.estimate import Target

from tests.baselines.views import BLOCK_ID, K, add, pose, render_cloud


@pytest.mark.parametrize("method", ["ppf", "fpfh", "fpfh-backend"])
def test_an_instance_beside_another_scores_as_alone(block_models, method):
    models_dir, mesh, d = block_models
    if method == "ppf":
        est = PPFEstimator.from_models(models_dir, None, PPFConfig(model_points=300, dense_points=5000))
    else:
        est = FPFHEstimator.from_models(models_dir, None, FPFHConfig(), backend=method == "fpfh-backend")
    Ts = [pose((20, 30, 0), (-90, 0, 800)), pose((-40, 10, 60), (90, 10, 850))]
    depth, cloud = render_cloud(mesh, Ts)
    both = est.estimate(depth, K, [Target(BLOCK_ID, cloud=cloud, max_instances=2)])
    assert len(both) == 2
    for p in both:
        T = min(Ts, key=lambda T: add(p.T_m2c, T, mesh))
        alone_depth, alone_cloud = render_cloud(mesh, [T])
        alone = est.estimate(alone_depth, K, [Target(BLOCK_ID, cloud=alone_cloud)])[0]
        assert add(p.T_m2c, T, mesh) < 0.1 * d and alone.score > 0.5
        assert p.score == pytest.approx(alone.score, abs=0.1)
