"""core.tensors: small_sum gives torch.sum's values, to the bit."""

import pytest
import torch

from torchtrack.core import small_sum
from torchtrack.core.tensors import SMALL_SUM_MAX


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 8])
@pytest.mark.parametrize("dim", [0, 1, -1])
def test_small_sum_equals_sum_to_the_bit(dtype, n, dim):
    g = torch.Generator().manual_seed(n)
    shape = [7, 5, 6]
    shape[dim] = n
    # magnitudes over many decades, so that another order of the adds would round differently somewhere
    x = torch.randn(*shape, generator=g, dtype=dtype) * 10.0 ** (4 * torch.randn(*shape, generator=g, dtype=dtype))
    for keepdim in (False, True):
        want = x.sum(dim, keepdim=keepdim)
        got = small_sum(x, dim, keepdim=keepdim)
        assert got.shape == want.shape
        assert torch.equal(got, want)


def test_small_sum_adds_in_order():
    # (1 + 1e16) − 1e16 = 0 in float64 where the adds go left to right, 1 in the other order: torch.sum's order
    x = torch.tensor([[1.0, 1e16, -1e16]], dtype=torch.float64)
    assert small_sum(x).item() == x.sum(-1).item() == 0.0
    assert SMALL_SUM_MAX >= 3


def test_small_sum_of_a_non_contiguous_view():
    x = torch.randn(4, 3, 6, dtype=torch.float64).transpose(1, 2)        # (4, 6, 3), strided
    assert torch.equal(small_sum(x), x.sum(-1))
    assert torch.equal(small_sum(x, 1), x.sum(1))                        # 6 entries: torch.sum itself


def test_index_dtype_is_int32_while_every_table_fits():
    from torchtrack.core import index_dtype

    assert index_dtype(1) == torch.int32 and index_dtype((1 << 31) - 1) == torch.int32
    assert index_dtype(1 << 31) == torch.int64 and index_dtype(10, 1 << 31, 5) == torch.int64
