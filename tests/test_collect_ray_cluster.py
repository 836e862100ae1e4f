"""Two eNAC iterations through a two-node Ray cluster equal the same iterations in one process.

``ray.cluster_utils.Cluster`` starts a head and a second node with one CPU each; ``make_collector(backend="ray",
num_workers=2)`` places one one-CPU remote collector on each. Both runs collect the episodes ``0 .. 2B-1`` and
update the search mean with ``ENAC`` after each batch, so the second batch also checks that the update reached
both nodes.
"""

import functools

import pytest
import torch

from mpskills.collect import make_collector
from mpskills.control import PDGravityController
from mpskills.learning import ENAC
from mpskills.policies import DMPPolicy, GaussianSearch
from mpskills.primitives import DMP
from mpskills.sim import make_env

ray = pytest.importorskip("ray", reason="ray is in the 'distributed' extra")
from ray.cluster_utils import Cluster  # noqa: E402

HORIZON, B, SEED = 6, 8, 3
ENV_FN = functools.partial(make_env, "via_point", robot="planar3", num_envs=2, horizon=HORIZON, init_noise=0.05,
                           dynamics_observations=True)
# batch 1: the draws bitwise, the dynamics to rounding (MKL GEMM of the DMP rollout with the workers' thread
# count, see tests/test_collect.py); the eNAC update carries it into the mean (~3e-10), so batch 2 runs means
# equal to MEAN_TOL and its thetas and dynamics follow them to LATER_TOL
DYNAMICS_TOL, MEAN_TOL, LATER_TOL = 1e-9, 1e-8, 1e-7


def _train(backend, **kwargs):
    """Two iterations: batch -> ``ENAC.update`` -> the next batch runs the new mean."""
    env = ENV_FN()
    dmp = DMP(env.n_dofs, 3, goal=env.q0 + 0.2, y0=env.q0, tau=HORIZON * env.dt, dtype=torch.float64)
    search = GaussianSearch(torch.zeros(dmp.n_parameters, dtype=torch.float64), 5.0)
    policy = DMPPolicy(dmp, PDGravityController(env.robot, 50.0, 5.0), env.dt, HORIZON, search=search, dynamics="sim")
    learner = ENAC(search)
    collector = make_collector(ENV_FN, policy, B, backend=backend, total_batches=2, seed=SEED, **kwargs)
    batches, means = [], []
    try:
        for batch in collector:
            batches.append(batch.clone())
            learner.update(batch)
            means.append(search.mean.detach().clone())
    finally:
        collector.shutdown()
    return batches, means


@pytest.fixture(scope="module")
def cluster():
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    ray.init(address=cluster.address)  # the driver joins the cluster (make_collector would otherwise)
    yield cluster
    ray.shutdown()
    cluster.shutdown()


def test_two_node_cluster_matches_local(cluster):
    local_batches, local_means = _train("local")
    batches, means = _train("ray", num_workers=2, ray_address=cluster.address)
    assert len(ray.nodes()) == 2 and all(node["Resources"].get("CPU") == 1 for node in ray.nodes())
    for t, (batch, reference) in enumerate(zip(batches, local_batches, strict=True)):
        assert batch["episode"][:, 0, 0].tolist() == list(range(t * B, (t + 1) * B))
        for key in reference.exclude("collector").keys(True, True):  # TorchRL's trajectory ids differ per worker
            if not reference[key].is_floating_point():  # episode numbers and keys, flags: exact
                tol = 0.0
            else:
                tol = LATER_TOL if t > 0 else 0.0 if key == "theta" else DYNAMICS_TOL
            torch.testing.assert_close(batch[key], reference[key], rtol=tol, atol=tol, msg=lambda m, k=key: f"{k}: {m}")
    assert not torch.equal(local_means[0], torch.zeros_like(local_means[0]))  # the learner moved the mean
    for mean, reference in zip(means, local_means, strict=True):
        torch.testing.assert_close(mean, reference, rtol=MEAN_TOL, atol=MEAN_TOL)
