"""The shared layers' restructured forms compute what the plain ones do, values and
gradients: gather_rows is indexing, concat_linear a Linear on the concatenation, last_valid
the row at its last valid step; batched_kmeans's numba rounds are its torch ones."""

import torch
from torch import nn

from models.cpu_kernels import lloyd_from_starts
from models.layers import (
    batched_kmeans,
    concat_linear,
    gather_rows,
    last_valid,
    lloyd_rounds,
    nearest_points,
    nearest_points_torch,
)


def test_gather_rows_is_indexing_forward_and_backward():
    torch.manual_seed(0)
    x = torch.randn(7, 3, 2, requires_grad=True)
    index = torch.tensor([[0, 6, 6], [2, 0, 1]])
    weight = torch.randn(2, 3, 3, 2)
    got = gather_rows(x, index)
    (grad_got,) = torch.autograd.grad((got * weight).sum(), x)
    expected = x[index]
    (grad_expected,) = torch.autograd.grad((expected * weight).sum(), x)
    assert got.shape == (2, 3, 3, 2)
    assert torch.equal(got, expected)
    torch.testing.assert_close(grad_got, grad_expected)
    # Row 6 is read twice and row 3 never: their gradients are the sums and zero.
    torch.testing.assert_close(grad_got[6], weight[0, 1] + weight[0, 2])
    assert torch.equal(grad_got[3], torch.zeros(3, 2))


def test_concat_linear_is_the_linear_on_the_gathered_concatenation():
    torch.manual_seed(1)
    linear = nn.Linear(2 + 3 + 1, 4)
    per_node, per_edge, kinds = torch.randn(5, 2), torch.randn(8, 3), torch.eye(1)
    src = torch.tensor([4, 0, 0, 1, 2, 3, 3, 4])
    kind = torch.zeros(8, dtype=torch.long)
    parts = [(per_node, src), (per_edge, None), (kinds, kind)]
    expected = linear(torch.cat([per_node[src], per_edge, kinds[kind]], -1))
    torch.testing.assert_close(concat_linear(linear, parts), expected)
    (grad,) = torch.autograd.grad(concat_linear(linear, parts).sum(), linear.weight)
    (grad_expected,) = torch.autograd.grad(expected.sum(), linear.weight)
    torch.testing.assert_close(grad, grad_expected)


def test_last_valid_reads_each_rows_last_valid_step():
    seq = torch.arange(2 * 4 * 1, dtype=torch.float32).view(2, 4, 1)
    mask = torch.tensor([[True, False, True, False], [False, False, False, False]])
    # Row 0: step 2 (a gap before it does not matter); row 1 has none: step 0.
    assert last_valid(seq, mask).flatten().tolist() == [2.0, 4.0]


def test_numba_kmeans_rounds_are_the_torch_rounds(monkeypatch):
    """Same assignment, sizes and centres as the torch reference: from random starts, at an
    iteration cap that stops some samples before they converge, with a start that empties
    (the far-away centre of sample 1 keeps its place), in float32 and float64."""
    g = torch.Generator().manual_seed(3)
    points = torch.randn(6, 40, 8, generator=g).cumsum(-1) * 3
    starts = points[:, torch.randperm(40, generator=g)[:5]].clone()
    starts[1, 4] = 1e3  # no point is nearest to it: the cluster stays empty
    for iters in (0, 1, 2, 20):
        for dtype in (torch.float32, torch.float64):
            x, c = points.to(dtype), starts.to(dtype)
            expected = lloyd_rounds(x, c, iters)
            got = lloyd_from_starts(x, c, iters)
            assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])
            assert torch.equal(got[2], expected[2])
            assert got[1][1, 4] == 0 and torch.equal(got[2][1, 4], c[1, 4])
    # batched_kmeans takes the numba rounds on CPU (unless CPU_KERNELS is off): the same result
    import models.cpu_kernels as kernels
    import models.layers as layers

    calls = []
    monkeypatch.setattr(
        kernels, "lloyd_from_starts", lambda *a: calls.append(1) or lloyd_from_starts(*a)
    )
    on = batched_kmeans(points, 5, 20, starts)
    monkeypatch.setattr(layers, "CPU_KERNELS", False)
    off = batched_kmeans(points, 5, 20, starts)
    assert len(calls) == 1
    assert all(torch.equal(a, b) for a, b in zip(on, off, strict=True))
    assert torch.equal(starts[1, 4], torch.full((8,), 1e3))  # the caller's starts untouched


def test_numba_nearest_points_are_the_torch_search():
    """The same squared distances and indices as the torch reference, with a tie (the lower
    index wins), a far padding slot and a NaN query (propagated, as torch's min does)."""
    g = torch.Generator().manual_seed(4)
    queries = torch.randn(3, 50, 2, generator=g) * 20
    centres = torch.randn(3, 30, 2, generator=g) * 20
    centres[0, 7] = centres[0, 3]  # a tie: index 3 must win
    queries[0, 0] = centres[0, 3] + 0.01
    centres[1, 29] = 1e6
    queries[2, 5, 0] = float("nan")
    got_squared, got_index = nearest_points(queries, centres)
    expected_squared, expected_index = nearest_points_torch(queries, centres)
    torch.testing.assert_close(got_squared, expected_squared, equal_nan=True, rtol=0, atol=0)
    assert torch.equal(got_index, expected_index)
    assert got_index[0, 0] == 3 and got_squared[2, 5].isnan()
