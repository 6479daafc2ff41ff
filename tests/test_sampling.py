"""Samplers: shapes, padding, probabilities, MBRM's optimality properties, validation."""

from pathlib import Path

import pytest
import torch

from sampling import (
    SAMPLERS,
    SamplingError,
    Selection,
    adam_kernel,
    expected_risk,
    get_sampler,
    native,
)
from sampling.adam import adam_refine
from sampling.kmedian import lloyd_weiszfeld
from sampling.mbrm import MBRM
from sampling.paper import paper_loop, random_init
from sampling.risk import Risk
from sampling.synthetic import synthetic_proposals

T = 12
# Small settings keep the default run fast; behaviour is the same as the defaults.
FAST = {"mbrm": {}, "oracle": {}}
FAST_PAPER = {"mode": "paper", "steps": 48}
ALL = [(name, FAST.get(name, {})) for name in SAMPLERS] + [("mbrm", FAST_PAPER)]
IDS = [n if not o.get("mode") else f"{n}-{o['mode']}" for n, o in ALL]
PROPOSAL_SAMPLERS = ("uniform", "categorical", "topk", "kmeans", "nms_kmeans")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def multimodal():
    return synthetic_proposals(agents=24, seed=3)


def padded_batch():
    """8 agents x 30 proposals; agent i has 30 - i valid ones. Padding holds NaN (agent 1)
    or far-away points (others), so any selection near padding is easy to spot."""
    traj, weight = synthetic_proposals(agents=8, members=3, seed=1)
    for a in range(8):
        n_pad = a
        if n_pad:
            weight[a, -n_pad:] = 0
            traj[a, -n_pad:] = float("nan") if a == 1 else 500.0
    weight = weight / weight.sum(-1, keepdim=True)
    return traj, weight


def nearest_valid_distance(selected, traj, weight):
    """ADE from each selected trajectory to the nearest valid proposal: [A,k]."""
    t = torch.where((weight > 0)[:, :, None, None], traj, torch.full_like(traj, 1e6))
    d = torch.linalg.vector_norm(selected[:, :, None] - t[:, None], dim=-1).mean(-1)
    return d.min(-1).values


def check_selection(sel: Selection, a: int, k: int):
    assert sel.traj.shape == (a, k, T, 2) and sel.prob.shape == (a, k)
    assert torch.isfinite(sel.traj).all()
    assert (sel.prob >= 0).all()
    assert torch.allclose(sel.prob.sum(-1), torch.ones(a, dtype=sel.prob.dtype), atol=1e-5)
    assert (sel.prob[:, :-1] >= sel.prob[:, 1:]).all(), "probabilities must be descending"


@pytest.mark.parametrize("name,options", ALL, ids=IDS)
def test_shapes_padding_and_probabilities(name, options):
    traj, weight = padded_batch()
    sel = get_sampler(name, **options)(traj, weight, 4)
    check_selection(sel, 8, 4)
    # Never near the padding (at 500 m or NaN), for proposal pickers exactly a valid proposal.
    assert (sel.traj.abs() < 200).all()
    if name in PROPOSAL_SAMPLERS:
        assert nearest_valid_distance(sel.traj, traj, weight).max() < 1e-6


@pytest.mark.parametrize("name,options", ALL, ids=IDS)
def test_probabilities_are_cell_masses(name, options, multimodal):
    traj, weight = multimodal
    sel = get_sampler(name, **options)(traj, weight, 5)
    d = torch.linalg.vector_norm(traj[:, :, None] - sel.traj[:, None], dim=-1).mean(-1)
    winner = d.argmin(-1)
    mass = torch.zeros_like(sel.prob).scatter_add_(1, winner, weight)
    if name == "mbrm" and options.get("mode") != "paper" or name in PROPOSAL_SAMPLERS + ("oracle",):
        assert torch.allclose(mass, sel.prob, atol=1e-5)


@pytest.mark.parametrize("mode", ["default", "paper"])
def test_mbrm_never_worse_than_its_initialisation(mode, multimodal):
    traj, weight = multimodal
    solver = MBRM(mode=mode, steps=64)
    sol = solver.solve(traj, weight, 6)
    assert (sol.risk <= sol.init_risk + 1e-5).all()
    assert (sol.risk < sol.init_risk - 1e-3).any(), "the solver should improve somewhere"
    # The reported risk is the true E_q[minADE_k] of the returned trajectories.
    assert torch.allclose(sol.risk, expected_risk(sol.centres, traj, weight), atol=1e-4)


def two_clusters():
    """70% of the mass on 14 straight proposals, 30% on 6 left-turning ones."""
    g = torch.Generator().manual_seed(0)
    t = torch.arange(1, T + 1, dtype=torch.float32)
    straight = torch.stack([torch.zeros(T), 2.0 * t], -1)
    left = torch.stack([-0.15 * t**2, 2.0 * t], -1)
    traj = torch.cat(
        [
            straight + 0.1 * torch.randn(14, T, 2, generator=g),
            left + 0.1 * torch.randn(6, T, 2, generator=g),
        ]
    )[None]
    weight = torch.cat([torch.full((14,), 0.7 / 14), torch.full((6,), 0.3 / 6)])[None]
    return traj, weight, straight, left


@pytest.mark.parametrize(
    "name,options",
    [("mbrm", {}), ("mbrm", {"mode": "paper"}), ("kmeans", {}), ("nms_kmeans", {}), ("oracle", {})],
    ids=["mbrm", "mbrm-paper", "kmeans", "nms_kmeans", "oracle"],
)
def test_two_clusters_land_on_both_with_their_masses(name, options):
    traj, weight, straight, left = two_clusters()
    sel = get_sampler(name, **options)(traj, weight, 2)
    ade = lambda a, b: torch.linalg.vector_norm(a - b, dim=-1).mean().item()  # noqa: E731
    assert ade(sel.traj[0, 0], straight) < 0.5
    assert ade(sel.traj[0, 1], left) < 0.5
    assert torch.allclose(sel.prob[0], torch.tensor([0.7, 0.3]), atol=1e-5)


@pytest.mark.parametrize(
    "name,options",
    [("topk", {}), ("nms_kmeans", {}), ("mbrm", {}), ("mbrm", {"restarts": 3}), ("oracle", {})],
    ids=["topk", "nms_kmeans", "mbrm", "mbrm-restarts", "oracle"],
)
def test_permutation_invariance_over_proposal_order(name, options, multimodal):
    traj, weight = multimodal
    perm = torch.randperm(traj.shape[1], generator=torch.Generator().manual_seed(5))
    sampler = get_sampler(name, **options)
    a, b = sampler(traj, weight, 5), sampler(traj[:, perm], weight[:, perm], 5)
    assert torch.allclose(a.traj, b.traj, atol=1e-4)
    assert torch.allclose(a.prob, b.prob, atol=1e-6)


def test_default_mode_beats_paper_mode(multimodal):
    traj, weight = multimodal
    ours = expected_risk(get_sampler("mbrm")(traj, weight, 10).traj, traj, weight)
    paper = expected_risk(get_sampler("mbrm", mode="paper")(traj, weight, 10).traj, traj, weight)
    assert ours.mean() <= paper.mean()


def test_ordered_selection_optimises_its_prefixes(multimodal):
    traj, weight = multimodal
    plain = get_sampler("mbrm")(traj, weight, 10)
    ordered = get_sampler("mbrm", ordered=True)(traj, weight, 10)
    check_selection(ordered, traj.shape[0], 10)
    for k in (1, 5):
        r_ordered = expected_risk(ordered.traj[:, :k], traj, weight).mean()
        r_plain = expected_risk(plain.traj[:, :k], traj, weight).mean()
        assert r_ordered <= r_plain + 1e-6, k
    # The list costs little at k = 10 compared with the plain optimum.
    r10 = expected_risk(ordered.traj, traj, weight).mean()
    assert r10 <= 1.15 * expected_risk(plain.traj, traj, weight).mean()


@pytest.mark.parametrize("risk", ["fde", "miss", {"ade": 1.0, "miss": 0.5}])
def test_other_risks_improve_on_their_initialisation(risk, multimodal):
    traj, weight = multimodal
    for mode in ("default", "paper"):
        sol = MBRM(mode=mode, risk=risk, steps=48, polish_steps=16).solve(traj, weight, 5)
        assert (sol.risk <= sol.init_risk + 1e-5).all()
        assert torch.allclose(sol.risk, expected_risk(sol.centres, traj, weight, risk), atol=1e-4)


@pytest.mark.parametrize("name", ["ade", "fde", "miss"])
def test_hand_written_gradient_matches_autograd(name):
    g = torch.Generator().manual_seed(2)
    y = torch.randn(3, 7, T, 2, generator=g, dtype=torch.float64) * 2
    c = torch.randn(3, 7, T, 2, generator=g, dtype=torch.float64).requires_grad_(True)
    scale = torch.rand(3, 7, generator=g, dtype=torch.float64)
    risk = Risk.parse(name, tau=0.5)
    (scale * risk.matched_loss(name, y, c)).sum().backward()
    with torch.no_grad():
        loss, grad = risk.matched_loss_grad(name, y, c.detach(), scale)
    assert torch.allclose(loss, risk.matched_loss(name, y, c.detach()))
    assert torch.allclose(grad, c.grad, atol=1e-10)


def needs_native_kernel():
    if adam_kernel.build().lib is None:
        pytest.skip("no C compiler here: the fused kernel is unavailable (eager path tested)")


@pytest.mark.parametrize("kernel", ["eager", "native"])
def test_batched_paper_mode_equals_the_per_agent_loop(kernel):
    if kernel == "native":
        needs_native_kernel()
    traj, weight = synthetic_proposals(agents=3, members=2, seed=4, dtype=torch.float64)
    init = random_init(traj, weight, 4, seed=0)
    loop = paper_loop(traj, weight, 4, steps=20, init=init)
    batched, _ = adam_refine(
        traj, weight, init, Risk.parse("ade"), ((4, 1.0),), 20, 0.1, False, kernel=kernel
    )
    assert torch.allclose(loop, batched, atol=1e-9)


@pytest.mark.parametrize("k,keep_best", [(1, True), (4, False), (4, True)])
def test_native_kernel_equals_the_eager_path(k, keep_best):
    """Same iterates in float64 (padding, a scaled risk, one or several centres); in float32
    the same to rounding over a few steps. (Over hundreds of steps both paths drift apart
    from the autograd loop and each other at the same rate: Adam's normalised steps amplify
    rounding; the risks reached stay equal on average.)"""
    needs_native_kernel()
    traj, weight = padded_batch()
    risk = Risk.parse({"ade": 2.0})
    for dtype, steps, tol in ((torch.float64, 30, 1e-9), (torch.float32, 5, 1e-4)):
        y, w = traj.to(dtype), weight.to(dtype)
        y = torch.where((w > 0)[:, :, None, None], y, torch.zeros((), dtype=dtype))
        init = random_init(y, w, k, seed=1)
        runs = [
            adam_refine(y, w, init, risk, ((k, 1.0),), steps, 0.1, keep_best, kernel=kernel)
            for kernel in ("eager", "native")
        ]
        (eager_c, eager_r), (native_c, native_r) = runs
        assert native_c.dtype == dtype and native_c.shape == init.shape
        assert torch.allclose(native_c, eager_c, atol=tol)
        assert torch.allclose(native_r, eager_r, atol=tol)
        assert torch.allclose(native_r, expected_risk(native_c, y, w, risk), atol=tol)


def test_native_kernel_falls_back_to_eager_with_one_warning(monkeypatch, caplog):
    monkeypatch.setattr(native, "_BUILT", {})
    monkeypatch.setenv("CC", "/nonexistent/cc")
    traj, weight = synthetic_proposals(agents=3, members=2, seed=4)
    init = random_init(traj, weight, 3, seed=0)
    args = (traj, weight, init, Risk.parse("ade"), ((3, 1.0),), 8, 0.1)
    with caplog.at_level("WARNING", logger="sampling.native"):
        fallback = adam_refine(*args, kernel="native")
        adam_refine(*args, kernel="native")  # a second call does not warn again
    eager = adam_refine(*args, kernel="eager")
    assert [r.levelname for r in caplog.records] == ["WARNING"]
    assert "eager torch path" in caplog.records[0].getMessage()
    assert torch.equal(fallback[0], eager[0]) and torch.equal(fallback[1], eager[1])


def test_geometric_median_on_a_heavy_point_stays_on_it():
    # Three "trajectories" along x; one holds 60% of the mass: the 1-median is that point.
    t = torch.ones(T, 1)
    traj = torch.stack([torch.cat([x * t, 0 * t], -1) for x in (0.0, 1.0, 10.0)])[None]
    weight = torch.tensor([[0.2, 0.6, 0.2]])
    start = traj[:, 2:3].clone()
    centres, risk, _ = lloyd_weiszfeld(traj, weight, start, ((1, 1.0),), max_iter=200, tol=1e-9)
    assert torch.allclose(centres[0, 0, :, 0], torch.ones(T), atol=1e-4)
    assert risk.item() == pytest.approx(0.2 * 1 + 0.2 * 9, abs=1e-3)


def test_expected_risk_matches_brute_force():
    traj, weight = synthetic_proposals(agents=4, members=2, seed=6)
    sel = traj[:, :3] + 0.3
    brute = torch.stack(
        [
            sum(
                weight[a, s]
                * min(
                    torch.linalg.vector_norm(traj[a, s] - sel[a, j], dim=-1).mean()
                    for j in range(3)
                )
                for s in range(traj.shape[1])
            )
            for a in range(4)
        ]
    )
    assert torch.allclose(expected_risk(sel, traj, weight), brute, atol=1e-5)


@pytest.mark.parametrize("name", ["uniform", "categorical", "kmeans", "mbrm"])
def test_deterministic_given_seed(name, multimodal):
    traj, weight = multimodal
    options = {"mode": "paper", "steps": 16} if name == "mbrm" else {}
    a = get_sampler(name, seed=7, **options)(traj, weight, 5)
    b = get_sampler(name, seed=7, **options)(traj, weight, 5)
    c = get_sampler(name, seed=8, **options)(traj, weight, 5)
    assert torch.equal(a.traj, b.traj) and torch.equal(a.prob, b.prob)
    assert not torch.equal(a.traj, c.traj)


def test_categorical_with_replacement_and_dtype_device_follow_input(multimodal):
    traj, weight = multimodal
    sel = get_sampler("categorical", with_replacement=True)(traj.double(), weight.double(), 5)
    check_selection(sel, traj.shape[0], 5)
    assert sel.traj.dtype == torch.float64 and sel.traj.device == traj.device
    sel = get_sampler("mbrm")(traj.double(), weight.double(), 3)
    assert sel.traj.dtype == torch.float64 and sel.prob.dtype == torch.float64


@pytest.mark.parametrize("name", ["uniform", "categorical", "topk"])
def test_runs_on_the_meta_device(name):
    traj = torch.empty(4, 20, T, 2, device="meta")
    weight = torch.empty(4, 20, device="meta")
    sel = get_sampler(name)(traj, weight, 3)
    assert sel.traj.device.type == "meta" and sel.traj.shape == (4, 3, T, 2)


def test_bad_input_is_refused_clearly():
    traj, weight = synthetic_proposals(agents=4, members=2, seed=0)
    sampler = get_sampler("topk")
    bad = traj.clone()
    bad[2, 5, 3, 0] = float("nan")
    with pytest.raises(SamplingError, match="proposal 5 of agent 2"):
        sampler(bad, weight, 3)
    bad = traj.clone()
    bad[1, 0, 0, 1] = float("inf")
    with pytest.raises(SamplingError, match="agent 1"):
        sampler(bad, weight, 3)
    neg = weight.clone()
    neg[3, 0] = -0.1
    with pytest.raises(SamplingError, match="negative value for agent 3"):
        sampler(traj, neg, 3)
    few = weight.clone()
    few[1, 3:] = 0
    few[1] /= few[1].sum()
    with pytest.raises(SamplingError, match="larger than the 3 valid .* of agent 1"):
        sampler(traj, few, 4)
    with pytest.raises(SamplingError, match="weight must be"):
        sampler(traj, weight[:, :-1], 3)
    with pytest.raises(SamplingError, match=r"\[A, S, T, 2\]"):
        sampler(traj[..., :1], weight, 3)
    with pytest.raises(SamplingError, match="sum to"):
        sampler(traj, weight * 2, 3)
    with pytest.raises(SamplingError, match="positive integer"):
        sampler(traj, weight, 0)
    with pytest.raises(SamplingError, match="valid samplers: uniform, categorical"):
        get_sampler("best")
    with pytest.raises(SamplingError, match="unknown risk term"):
        get_sampler("mbrm", risk="offroad")
    with pytest.raises(SamplingError, match="kernel must be one of native, eager"):
        get_sampler("mbrm", mode="paper", kernel="gpu")
    with pytest.raises(SamplingError, match="bad options"):
        get_sampler("topk", threshold=1.0)
    # Padding may hold NaN: only weighted proposals must be finite.
    padded = traj.clone()
    padded[0, -1] = float("nan")
    w = weight.clone()
    w[0, -1] = 0
    w[0] /= w[0].sum()
    check_selection(sampler(padded, w, 3), 4, 3)


def test_every_sampler_config_builds_a_working_sampler():
    hydra = pytest.importorskip("hydra.utils")
    omegaconf = pytest.importorskip("omegaconf")
    configs = sorted((Path(__file__).resolve().parents[1] / "configs" / "sampler").glob("*.yaml"))
    assert len(configs) >= 7
    traj, weight = synthetic_proposals(agents=3, members=2, seed=2)
    for path in configs:
        cfg = omegaconf.OmegaConf.load(path)
        if cfg.get("mode") == "paper":
            cfg.steps = 8
        sampler = hydra.instantiate(cfg)
        check_selection(sampler(traj, weight, 3), 3, 3)
