"""The sparse convolution against dense conv3d / conv_transpose3d, forward and backward, with two threads."""

import pytest
import torch
import torch.nn.functional as F

from lidarplace.models.sparse import (
    SparseConv3d,
    SparseConvTranspose3d,
    SparseTensor,
    kernel_offsets,
    to_dense,
    voxelize,
)

GRID = (9, 8, 7)


@pytest.fixture(autouse=True)
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def random_sparse(channels=3, batch=2, density=0.15, seed=0):
    generator = torch.Generator().manual_seed(seed)
    active = torch.rand(batch, *GRID, generator=generator) < density
    coords = torch.nonzero(active)
    feats = torch.randn(len(coords), channels, generator=generator, dtype=torch.float64)
    return SparseTensor(coords, feats.requires_grad_(True))


def dense_weight(conv):
    k = conv.weight.shape[0]
    size = round(k ** (1 / 3))
    # offsets enumerate (dx, dy, dz) with z fastest, as the dense kernel's last three axes do
    return conv.weight.detach().clone().reshape(size, size, size, *conv.weight.shape[1:]).permute(4, 3, 0, 1, 2)


@pytest.mark.parametrize(("kernel", "stride", "dilation"), [(3, 1, 1), (3, 1, 2), (1, 1, 1), (2, 2, 1), (3, 2, 1),
                                                            (5, 1, 1)])
def test_sparse_conv_matches_dense(kernel, stride, dilation):
    torch.manual_seed(1)
    x = random_sparse()
    conv = SparseConv3d(3, 4, kernel, stride, dilation).double()
    with torch.no_grad():
        conv.bias.normal_()
    y = conv(x)
    # two zero planes past the grid let a strided kernel reach past its last site, as the sparse one does
    padded = tuple(size + 2 for size in GRID)
    dense_in = to_dense(SparseTensor(x.coords, x.feats.detach()), padded).requires_grad_(True)
    weight = dense_weight(conv).requires_grad_(True)
    pad = (kernel - 1) // 2 * dilation if kernel % 2 else 0
    dense_out = F.conv3d(dense_in, weight, conv.bias.detach(), stride=stride, padding=pad, dilation=dilation)
    b, i, j, k = y.coords.T
    expected = dense_out[b, :, i, j, k]
    assert y.stride == stride and len(y.coords) > 20
    assert torch.allclose(y.feats, expected, atol=1e-10)

    upstream = torch.randn_like(y.feats)
    (y.feats * upstream).sum().backward()
    (expected * upstream).sum().backward()
    b, i, j, k = x.coords.T
    assert torch.allclose(x.feats.grad, dense_in.grad[b, :, i, j, k], atol=1e-10)
    sparse_weight_grad = conv.weight.grad.reshape(kernel, kernel, kernel, 3, 4).permute(4, 3, 0, 1, 2)
    assert torch.allclose(sparse_weight_grad, weight.grad, atol=1e-10)


@pytest.mark.parametrize(("kernel", "stride", "dilation"), [(3, 1, 1), (3, 1, 2), (2, 2, 1), (3, 2, 1)])
def test_periodic_axis_matches_circular_padding(kernel, stride, dilation):
    period = 8
    generator = torch.Generator().manual_seed(3)
    coords = torch.nonzero(torch.rand(2, period, 6, 5, generator=generator) < 0.3)
    x = SparseTensor(coords, torch.randn(len(coords), 3, generator=generator, dtype=torch.float64), period=period)
    conv = SparseConv3d(3, 4, kernel, stride, dilation).double()
    y = conv(x)
    pad = (kernel - 1) // 2 * dilation if kernel % 2 else 0
    dense = to_dense(x, (period, 6 + 2, 5 + 2))
    wrapped = torch.cat([dense[:, :, period - pad:], dense, dense[:, :, :pad]], 2) if pad else dense
    expected_grid = F.conv3d(F.pad(wrapped, (pad, pad, pad, pad)), dense_weight(conv), conv.bias.detach(),
                             stride=stride, dilation=dilation)
    b, i, j, k = y.coords.T
    assert y.period == period and int(i.max()) < period // stride
    assert torch.allclose(y.feats, expected_grid[b, :, i, j, k], atol=1e-10)
    if pad:  # sites at the two ends of x see each other
        assert not torch.allclose(y.feats, conv(SparseTensor(x.coords, x.feats)).feats)


def test_period_must_fit_the_strides():
    x = SparseTensor(torch.zeros(1, 4, dtype=torch.long), torch.zeros(1, 3), stride=2, period=6)
    with pytest.raises(ValueError, match="period of 6"):
        SparseConv3d(3, 3, 2, stride=2)(x)


def test_transposed_conv_matches_dense():
    torch.manual_seed(2)
    fine = random_sparse(density=0.3)
    down = SparseConv3d(3, 5, 2, 2).double()
    coarse = down(fine)
    coarse = coarse.replace(coarse.feats.detach().requires_grad_(True))
    up = SparseConvTranspose3d(5, 2, 2).double()
    y = up(coarse, fine.coords)
    coarse_shape = tuple((s + 1) // 2 for s in GRID)
    dense_in = to_dense(SparseTensor(coarse.coords, coarse.feats.detach()), coarse_shape).requires_grad_(True)
    weight = up.weight.detach().clone().reshape(2, 2, 2, 5, 2).permute(3, 4, 0, 1, 2).requires_grad_(True)
    dense_out = F.conv_transpose3d(dense_in, weight, up.bias.detach(), stride=2)
    b, i, j, k = fine.coords.T
    expected = dense_out[b, :, i, j, k]
    assert y.stride == 1 and torch.allclose(y.feats, expected, atol=1e-10)
    upstream = torch.randn_like(y.feats)
    (y.feats * upstream).sum().backward()
    (expected * upstream).sum().backward()
    b, i, j, k = coarse.coords.T
    assert torch.allclose(coarse.feats.grad, dense_in.grad[b, :, i, j, k], atol=1e-10)
    assert torch.allclose(up.weight.grad.reshape(2, 2, 2, 5, 2).permute(3, 4, 0, 1, 2), weight.grad, atol=1e-10)


def test_negative_coordinates_and_batches_stay_apart():
    coords = torch.tensor([[0, -3, 0, 0], [1, -2, 0, 0], [0, -2, 0, 0]])
    x = SparseTensor(coords, torch.ones(3, 1, dtype=torch.float64))
    conv = SparseConv3d(1, 1, 3, bias=False).double()
    with torch.no_grad():
        conv.weight.fill_(1.0)
    # batch 0 has two neighbouring sites, batch 1 one lone site
    assert conv(x).feats.squeeze(1).tolist() == [2.0, 1.0, 2.0]


def test_voxelize_means_and_offsets():
    points = [torch.tensor([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.5, 0.2, 0.2]]), torch.tensor([[0.0, 0.0, 0.0]])]
    x = voxelize(points, voxel_size=1.0, features=[torch.tensor([[1.0], [3.0], [5.0]]), torch.tensor([[7.0]])])
    assert x.coords.tolist() == [[0, 0, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0]]
    assert x.feats.squeeze(1).tolist() == [2.0, 5.0, 7.0]
    assert len(kernel_offsets(3)) == 27 and kernel_offsets(2).min() == 0


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        SparseTensor(torch.zeros(3, 3, dtype=torch.long), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="feats must be"):
        SparseTensor(torch.zeros(3, 4, dtype=torch.long), torch.zeros(2, 1))
