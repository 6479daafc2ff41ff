"""Default MBRM's fused k-median kernel (sampling/kmedian_kernel.py) against the torch path."""

import pytest
import torch

from sampling import SamplingError, expected_risk, kmedian_kernel, native
from sampling.adam import BOUND_SLACK
from sampling.cells import cell_masses, gather_traj
from sampling.kmedian import greedy_facility_location, lloyd_weiszfeld
from sampling.mbrm import MBRM
from sampling.synthetic import synthetic_proposals
from sampling.validation import check_inputs

T = 12
SINGLE = ((6, 1.0),)
ORDERED = ((1, 1.0), (3, 0.5), (6, 1.0))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def lib():
    """Skips without a compiler; the kernels themselves are looked up per dtype."""
    built = kmedian_kernel.build()
    if built.lib is None:
        pytest.skip(f"no C compiler here ({built.error}): the torch path is tested elsewhere")
    return built.lib


def kernel_for(dtype):
    return kmedian_kernel.build(dtype=dtype).lib


def padded(dtype=torch.float64, agents=12, seed=5):
    """Synthetic agents with 0 to 11 padded proposals (NaN in the padding of agent 1)."""
    traj, weight = synthetic_proposals(agents=agents, members=4, seed=seed, dtype=dtype)
    for a in range(agents):
        if a % 12:
            weight[a, -(a % 12) :] = 0
            traj[a, -(a % 12) :] = float("nan") if a == 1 else 300.0
    return check_inputs(traj, weight / weight.sum(-1, keepdim=True), 6)


def run_kernel(traj, weight, levels, k=6, start=None, tol=2e-2, max_iter=100):
    return kmedian_kernel.kmedian_ade(
        kernel_for(traj.dtype),
        traj,
        weight,
        k,
        levels,
        max_iter,
        tol,
        1,
        12,
        BOUND_SLACK,
        start=start,
    )


def run_torch(traj, weight, levels, k=6, start=None, tol=2e-2, max_iter=100):
    if start is None:
        start = gather_traj(traj, greedy_facility_location(traj, weight, k, 12))
    return lloyd_weiszfeld(traj, weight, start, levels, max_iter, tol, 1)


@pytest.mark.parametrize("levels", [SINGLE, ORDERED], ids=["single", "ordered"])
@pytest.mark.parametrize("tol", [2e-2, 1e-6])
def test_kernel_equals_the_torch_path_in_float64(lib, levels, tol):
    """Same greedy start, same rounds, same best iterate: equal up to summation order."""
    traj, weight = padded()
    out = run_kernel(traj, weight, levels, tol=tol)
    centres, risk, init_risk = run_torch(traj, weight, levels, tol=tol)
    assert out.centres.dtype == torch.float64 and out.centres.shape == centres.shape
    assert torch.allclose(out.centres, centres, atol=1e-9)
    assert torch.allclose(out.risk, risk, atol=1e-10)
    assert torch.allclose(out.init_risk, init_risk, atol=1e-10)
    assert (out.rounds >= 1).all()


def test_kernel_risk_and_masses_describe_its_centres(lib):
    traj, weight = padded()
    out = run_kernel(traj, weight, SINGLE)
    assert torch.allclose(out.risk, expected_risk(out.centres, traj, weight), atol=1e-12)
    assert torch.allclose(out.masses, cell_masses(out.centres, traj, weight), atol=1e-12)
    assert run_kernel(traj, weight, ((2, 1.0), (6, 0.0))).masses is None  # no k level


def test_kernel_is_never_worse_than_its_start(lib):
    traj, weight = padded(agents=24, seed=9)
    for start in (None, traj[:, :6].clone(), traj[:, 10:16].clone()):  # greedy or given
        out = run_kernel(traj, weight, ORDERED, start=start)
        assert (out.risk <= out.init_risk).all()
        assert (out.risk < out.init_risk).float().mean() > 0.5  # and it does move


def test_empty_centre_jumps_onto_the_costliest_proposal(lib):
    """Two identical starting centres: the second wins no proposal (ties go to the first),
    so after one round it sits on the proposal that cost the most under the start. (The
    torch path breaks such exact ties by topk's order, so it is not compared here.)"""
    traj, weight = padded(agents=4, seed=2)
    start = traj[:, [0, 0, 5, 9, 20, 30]].clone()
    out = run_kernel(traj, weight, SINGLE, start=start, max_iter=1)
    assert (out.risk < out.init_risk).all()
    ade = (traj[:, :, None] - start[:, None]).norm(dim=-1).mean(-1)  # [A,S,k]
    costliest = (weight * ade.amin(-1)).argmax(-1)
    assert torch.allclose(out.centres[:, 1], gather_traj(traj, costliest[:, None])[:, 0])


def test_two_clusters_get_one_centre_each_with_their_masses(lib):
    g = torch.Generator().manual_seed(0)
    line = torch.linspace(0.5, 6, T, dtype=torch.float64)
    left = torch.stack([-5 + 0 * line, line], -1)
    right = torch.stack([5 + 0 * line, line], -1)
    traj = torch.cat(
        [
            left + 0.1 * torch.randn(7, T, 2, generator=g, dtype=torch.float64),
            right + 0.1 * torch.randn(3, T, 2, generator=g, dtype=torch.float64),
        ]
    )
    weight = torch.tensor([0.1] * 10, dtype=torch.float64)
    sel = MBRM()(traj[None], weight[None], 2)
    assert sel.traj[0, 0, :, 0].mean() < -4.5 and sel.traj[0, 1, :, 0].mean() > 4.5
    assert torch.allclose(sel.prob[0], torch.tensor([0.7, 0.3], dtype=torch.float64))


def test_geometric_median_stays_on_a_heavy_point(lib):
    """Vardi-Zhang: the 1-median of (0, 1, 10) with 60% of the mass on 1 is that point."""
    t = torch.ones(T, 1, dtype=torch.float64)
    traj = torch.stack([torch.cat([x * t, 0 * t], -1) for x in (0.0, 1.0, 10.0)])[None]
    weight = torch.tensor([[0.2, 0.6, 0.2]], dtype=torch.float64)
    out = run_kernel(traj, weight, ((1, 1.0),), k=1, start=traj[:, 2:3].clone(), tol=1e-9)
    assert torch.allclose(out.centres[0, 0, :, 0], torch.ones(T, dtype=torch.float64), atol=1e-6)


@pytest.mark.parametrize(
    "options", [{}, {"ordered": True}, {"restarts": 3, "tol": 1e-4}], ids=["plain", "ordered", "3x"]
)
def test_mbrm_native_selection_equals_eager(lib, options):
    traj, weight = padded()
    native_sel = MBRM(**options)(traj, weight, 6)
    eager_sel = MBRM(kernel="eager", **options)(traj, weight, 6)
    assert torch.allclose(native_sel.traj, eager_sel.traj, atol=1e-9)
    assert torch.allclose(native_sel.prob, eager_sel.prob, atol=1e-12)


def test_float32_matches_the_torch_path_to_rounding(lib):
    traj, weight = padded(dtype=torch.float32, agents=48, seed=3)
    out = run_kernel(traj, weight, SINGLE)
    _, risk, init_risk = run_torch(traj, weight, SINGLE)
    assert out.centres.dtype == torch.float32
    assert torch.allclose(out.init_risk, init_risk, rtol=1e-5)
    # A near-tie can flip a stopping decision in float32; the mean risk stays the same.
    assert abs(float(out.risk.mean() - risk.mean())) < 1e-4
    assert (out.risk <= out.init_risk).all()


def test_mbrm_uses_the_kernel_only_where_it_applies(lib, monkeypatch):
    calls = []
    real = kmedian_kernel.kmedian_ade
    monkeypatch.setattr(
        kmedian_kernel, "kmedian_ade", lambda *a, **kw: calls.append(1) or real(*a, **kw)
    )
    traj, weight = padded(agents=3)
    for options, used in (
        ({}, True),
        ({"ordered": True}, True),
        ({"kernel": "eager"}, False),
        ({"restarts": 3}, True),
        ({"restarts": 4}, False),
        ({"risk": "fde"}, False),
        ({"polish_steps": 2}, False),
    ):
        calls.clear()
        MBRM(**options)(traj, weight, 6)
        assert bool(calls) == used, options


def test_falls_back_to_torch_with_one_warning(monkeypatch, caplog):
    monkeypatch.setattr(native, "_BUILT", {})
    monkeypatch.setenv("CC", "/nonexistent/cc")
    traj, weight = padded(agents=3)
    with caplog.at_level("WARNING", logger="sampling.native"):
        fallback = MBRM()(traj, weight, 6)
        MBRM()(traj, weight, 6)  # a second call does not warn again
    eager = MBRM(kernel="eager")(traj, weight, 6)
    assert [r.levelname for r in caplog.records] == ["WARNING"]
    assert "eager torch path" in caplog.records[0].getMessage()
    assert torch.equal(fallback.traj, eager.traj) and torch.equal(fallback.prob, eager.prob)


def test_too_few_valid_proposals_is_an_error(lib):
    traj, weight = padded(agents=3)
    weight = weight.clone()
    weight[2, 3:] = 0
    with pytest.raises(SamplingError, match="agent 2 has fewer than k=6"):
        run_kernel(traj, weight, SINGLE)
