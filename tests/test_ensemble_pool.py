"""Pooling weights, member-weight validation and fitting, sampler permutation invariance."""

import numpy as np
import pytest
import torch

from common.errors import EnsembleError
from ensemble.pool import pool
from ensemble.proposals import ProposalSet
from ensemble.weights import fit_member_weights
from tests.fixtures.ensemble import fabricate_targets, member_proposals

AGENTS = 8


def _set(targets, model, seed, passes=1, modes=10):
    traj, prob = member_proposals(targets, model, seed, passes, modes)
    meta = {"model": model, "seed": seed, "passes": passes, "data_hash": "h"}
    return ProposalSet(list(targets.tokens), traj, prob, meta)


@pytest.fixture(scope="module")
def targets():
    return fabricate_targets(AGENTS, seed=5)


@pytest.fixture(scope="module")
def members(targets):
    return [
        _set(targets, "lapred", 0),
        _set(targets, "pgp", 1, modes=6),
        _set(targets, "laformer", 0, passes=4),
    ]


def test_weights_are_w_over_m_times_p_and_sum_to_one(members):
    pooled = pool(members)
    assert pooled.traj.shape == (AGENTS, 10 + 6 + 40, 12, 2)
    torch.testing.assert_close(pooled.weight.sum(1), torch.ones(AGENTS), atol=1e-5, rtol=0)
    source = pooled.source
    for index, member in enumerate(members):
        in_member = source[:, 0] == index
        expected = member.prob.reshape(AGENTS, -1) / (3 * member.passes)
        np.testing.assert_allclose(pooled.weight[:, in_member].numpy(), expected, rtol=1e-5)
        # Each pass (pseudo-member) carries 1 / (M * P) of the mass.
        for p in range(member.passes):
            mass = pooled.weight[:, in_member & (source[:, 1] == p)].sum(1)
            torch.testing.assert_close(mass, torch.full((AGENTS,), 1 / (3 * member.passes)))
    np.testing.assert_array_equal(pooled.traj[:, :10].numpy(), members[0].traj[:, 0])


def test_member_weights_scale_each_member(members):
    pooled = pool(members, member_weights=[0.5, 0.25, 0.25])
    mass = [pooled.weight[:, pooled.source[:, 0] == i].sum(1) for i in range(3)]
    torch.testing.assert_close(mass[0], torch.full((AGENTS,), 0.5))
    torch.testing.assert_close(mass[2], torch.full((AGENTS,), 0.25))


@pytest.mark.parametrize(
    ("weights", "match"),
    [([0.5, 0.6, -0.1], ">= 0"), ([0.5, 0.2, 0.2], "sum to"), ([0.5, 0.5], "3 members")],
)
def test_bad_member_weights_are_refused(members, weights, match):
    with pytest.raises(EnsembleError, match=match):
        pool(members, member_weights=weights)


def test_empty_ensemble_and_k_too_large_are_refused(members):
    with pytest.raises(EnsembleError, match="empty ensemble"):
        pool([])
    pooled = pool(members[:1])
    pooled.require_k(10)
    with pytest.raises(EnsembleError, match="larger than the 10 pooled"):
        pooled.require_k(11)


# KMeans is left out on purpose: its seeded k-means++ draws index proposals by position.
@pytest.mark.parametrize("name", ["topk", "mbrm"])
def test_deterministic_samplers_ignore_member_order(members, targets, name):
    """Pooling the same members in another order gives the same selection (as a set)."""
    from sampling import get_sampler

    sampler = get_sampler(name)
    origin = torch.from_numpy(targets.pose[:, :2]).float()
    results = []
    for order in ([0, 1, 2], [2, 0, 1]):
        pooled = pool([members[i] for i in order]).shifted(origin)
        selection = sampler(pooled.traj, pooled.weight, 5)
        key = selection.traj.flatten(2)
        ranks = torch.argsort(key[..., 0] * 1000 + key[..., -1], dim=1)
        results.append(
            (torch.gather(key, 1, ranks[..., None].expand_as(key)), selection.prob.sort(1).values)
        )
    torch.testing.assert_close(results[0][0], results[1][0], atol=1e-3, rtol=0)
    torch.testing.assert_close(results[0][1], results[1][1], atol=1e-4, rtol=0)


def test_fitted_weights_favour_the_member_that_explains_the_ground_truth(targets):
    good = _set(targets, "pgp", 0)
    # Put one mode of the good member on the ground truth; move a bad member 8 m aside.
    good.traj[:, 0, 0] = targets.gt
    good.prob[:, 0] = 0.5 / 9
    good.prob[:, 0, 0] = 0.5
    bad = _set(targets, "lapred", 0)
    bad.traj += 8.0
    weights = fit_member_weights([bad, good], targets.gt, bandwidth=2.0, prior=0.0)
    assert weights.shape == (2,) and abs(weights.sum() - 1) < 1e-9
    assert weights[1] > 0.95
    # The prior keeps the weak member in play.
    shrunk = fit_member_weights([bad, good], targets.gt, bandwidth=2.0, prior=0.5)
    assert 0.05 < shrunk[0] < weights[1]
