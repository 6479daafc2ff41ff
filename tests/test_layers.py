"""The shared layers' restructured forms compute what the plain ones do, values and
gradients: gather_rows is indexing, concat_linear a Linear on the concatenation, last_valid
the row at its last valid step."""

import torch
from torch import nn

from models.layers import concat_linear, gather_rows, last_valid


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
