"""The map-aware risk term "offroad" (sampling/offroad.py) in both MBRM solvers."""

import pytest
import torch

from sampling import OffroadField, SamplingError, expected_risk, get_sampler
from sampling.risk import Risk
from tests.fixtures.sampling import synthetic_proposals

pytestmark = pytest.mark.usefixtures("one_torch_thread")

RES = 0.5


def half_plane_field(agents: int, x_edge: float = 1.0, dtype=torch.float64) -> OffroadField:
    """Drivable for x < x_edge (agent coordinates, offset 0 except agent 1's): sdf = x - x_edge."""
    xs = (torch.arange(400, dtype=dtype) + 0.5) * RES - 100.0
    grid = (xs - x_edge).expand(400, 400)[None].clone()
    origin = torch.tensor([[-100.0, -100.0]], dtype=dtype)
    offset = torch.zeros(agents, 2, dtype=dtype)
    return OffroadField(grid, origin, RES, torch.zeros(agents, dtype=torch.long), offset, 0.5)


@pytest.fixture(scope="module")
def proposals():
    return synthetic_proposals(agents=24, members=6, modes=10, seed=3, dtype=torch.float64)


def test_value_is_the_ade_risk_plus_the_mean_penalty(proposals):
    traj, weight = proposals
    field = half_plane_field(traj.shape[0])
    sel = get_sampler("mbrm")(traj, weight, 5)
    mixed = expected_risk(sel.traj, traj, weight, {"ade": 1.0, "offroad": 2.0}, field=field)
    ade = expected_risk(sel.traj, traj, weight, "ade")
    sdf = sel.traj[..., 0] - 1.0
    penalty = (0.5 * torch.nn.functional.softplus(sdf / 0.5)).mean(-1).mean(-1)
    torch.testing.assert_close(mixed, ade + 2.0 * penalty)


def test_gradient_of_the_term_matches_finite_differences(proposals):
    traj, weight = proposals
    field = half_plane_field(traj.shape[0])
    risk = Risk.parse({"ade": 1.0, "offroad": 1.5}).bind(field)
    levels = ((1, 1.0), (3, 0.5))
    c = traj[:, :3].clone() + 0.3
    value, grad = risk.selection_grad(c, levels)
    torch.testing.assert_close(value, risk.selection_risk(c, levels))
    eps = 1e-6
    bumped = c.clone()
    bumped[:, 1, 4, 0] += eps
    numeric = (risk.selection_risk(bumped, levels) - value) / eps
    torch.testing.assert_close(grad[:, 1, 4, 0], numeric, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("mode", ["default", "paper"])
def test_map_risk_keeps_selections_on_the_drivable_side(proposals, mode):
    """A quarter of the proposal mass ends right of x = 15 m: the map-aware solvers pull
    their picks back at a bounded cost in ADE risk, never above their start's mixed risk."""
    traj, weight = proposals
    field = half_plane_field(traj.shape[0], x_edge=15.0)
    plain = get_sampler("mbrm", mode=mode)(traj, weight, 5)
    polish = {"polish_steps": 256, "polish_lr": 0.1} if mode == "default" else {}
    mapped_sampler = get_sampler("mbrm", mode=mode, risk={"ade": 1.0, "offroad": 2.0}, **polish)
    mapped = mapped_sampler(traj, weight, 5, field=field)
    offroad = lambda sel: (sel.traj[..., 0] > 15.0).any(-1).double().mean()  # noqa: E731
    assert offroad(plain) > 0.2
    assert offroad(mapped) <= 0.5 * offroad(plain)
    ade_plain = expected_risk(plain.traj, traj, weight).mean()
    assert expected_risk(mapped.traj, traj, weight).mean() < 1.3 * ade_plain
    solution = mapped_sampler.solve(traj, weight, 5, field=field)
    assert torch.all(solution.risk <= solution.init_risk + 1e-9)
    torch.testing.assert_close(mapped.prob.sum(-1), torch.ones(traj.shape[0], dtype=traj.dtype))


def test_float32_and_chunked_agents_agree_with_float64(proposals):
    traj, weight = proposals
    field = half_plane_field(traj.shape[0])
    lam = {"ade": 1.0, "offroad": 2.0}
    full = get_sampler("mbrm", risk=lam)(traj, weight, 5, field=field)
    half = get_sampler("mbrm", risk=lam)(
        traj[:12], weight[:12], 5, field=field.subset(slice(0, 12))
    )
    torch.testing.assert_close(full.traj[:12], half.traj)
    single = get_sampler("mbrm", risk=lam)(traj.float(), weight.float(), 5, field=field)
    assert single.traj.dtype == torch.float32
    assert (single.traj.double() - full.traj).abs().max() < 0.05


def test_offroad_without_a_field_is_one_line():
    traj, weight = synthetic_proposals(agents=4, members=2, modes=5, seed=0)
    with pytest.raises(SamplingError, match="needs the drivable-area field"):
        get_sampler("mbrm", risk={"ade": 1.0, "offroad": 1.0})(traj, weight, 3)
    with pytest.raises(SamplingError, match="4 agents"):
        get_sampler("mbrm", risk={"ade": 1.0, "offroad": 1.0})(
            traj[:3], weight[:3], 3, field=half_plane_field(4, dtype=torch.float32)
        )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_map_risk_on_the_gpu(proposals):
    traj, weight = (t.cuda() for t in proposals)
    field = half_plane_field(traj.shape[0])
    sel = get_sampler("mbrm", risk={"ade": 1.0, "offroad": 2.0})(traj, weight, 5, field=field)
    assert sel.traj.is_cuda
