"""The fast Eq. 3 core (attention_core.deformable_attention_core / _3d) against its plain
grid_sample formulation (the *_reference functions): outputs and the gradients w.r.t.
all three tensor inputs, hand-computed values, gradcheck, determinism and bad inputs.
Every test runs with both implementations of the fast core (VOXFORMER_EDU_KERNEL: the
PyTorch path and the compiled kernel, which is skipped where it cannot be built)."""

import math

import pytest
import torch

from voxformer_edu import attention_core as core

torch.set_num_threads(1)

FAST = {2: core.deformable_attention_core, 3: core.deformable_attention_core_3d}


@pytest.fixture(autouse=True, params=core.KERNELS)
def kernel(request, monkeypatch):
    """Each test once per implementation of the fast core."""
    monkeypatch.setenv("VOXFORMER_EDU_KERNEL", request.param)
    if request.param == "compiled" and core.compiled_kernel() is None:
        pytest.skip("the compiled kernel cannot be built here (a C++ compiler and ninja are needed)")
    return request.param
REFERENCE = {2: core.deformable_attention_core_reference, 3: core.deformable_attention_core_3d_reference}


def random_inputs(shapes, N=2, Lq=6, M=2, P=3, D=4, low=-0.3, high=1.3, dtype=torch.float32, seed=0):
    """value (N, S, M, D), spatial_shapes (L, dims), locations (N, Lq, M, L, P, dims) uniform in
    [low, high] (so partly outside the maps), weights (N, Lq, M, L, P) in [0, 1].

    In float32 the locations are multiples of 2^-12: the two formulations turn a location
    into a cell coordinate by different float operations (location · n - 0.5 against
    grid_sample's unnormalisation of 2 · location - 1), which agree bit for bit only
    there. Elsewhere they differ in the last bit, and the gradient w.r.t. a location
    amplifies that by the map size squared (~1e-3 on a 24 x 77 map); the float64 tests
    cover arbitrary locations.
    """
    g = torch.Generator().manual_seed(seed)
    dims, L = len(shapes[0]), len(shapes)
    S = sum(math.prod(s) for s in shapes)
    value = torch.randn(N, S, M, D, generator=g, dtype=dtype)
    locations = low + (high - low) * torch.rand(N, Lq, M, L, P, dims, generator=g, dtype=dtype)
    if dtype == torch.float32:
        locations = (locations * 4096).round() / 4096
    weights = torch.rand(N, Lq, M, L, P, generator=g, dtype=dtype)
    return value, torch.tensor(shapes), locations, weights


def output_and_gradients(op, value, spatial_shapes, locations, weights, grad):
    """op's output and its gradients w.r.t. value, locations and weights for the output gradient `grad`."""
    inputs = [t.detach().clone().requires_grad_() for t in (value, locations, weights)]
    out = op(inputs[0], spatial_shapes, inputs[1], inputs[2])
    return (out, *torch.autograd.grad(out, inputs, grad))


def assert_matches_reference(dims, value, spatial_shapes, locations, weights, atol=1e-5):
    """The fast op's output and gradients equal the reference's to rtol 1e-5 (and atol).

    The gradient w.r.t. the locations is compared per cell (divided by the cells per unit
    of location along each axis): it is a difference of nearly equal corner terms times
    the map size, so float32 rounding in it grows with the map; per cell, both
    formulations round the same way.
    """
    grad = torch.randn(value.shape[0], locations.shape[1], value.shape[2] * value.shape[3],
                       generator=torch.Generator().manual_seed(1), dtype=value.dtype)
    fast = output_and_gradients(FAST[dims], value, spatial_shapes, locations, weights, grad)
    reference = output_and_gradients(REFERENCE[dims], value, spatial_shapes, locations, weights, grad)
    cells = (spatial_shapes.flip(-1) if dims == 2 else spatial_shapes).to(value.dtype)  # (L, dims) along x, y(, z)
    per_cell = (1, 1, cells[:, None, :], 1)  # (L, 1, dims) broadcasts over (N, Lq, M, L, P, dims)
    for name, f, r, scale in zip(("output", "d value", "d locations", "d weights"), fast, reference, per_cell):
        torch.testing.assert_close(f / scale, r / scale, rtol=1e-5, atol=atol, msg=lambda m: f"{name}: {m}")


# ----------------------------------------------------------------------------------------
# Fast against reference, float32


@pytest.mark.parametrize(
    "shapes",
    [
        [(3, 4)],
        [(5, 7), (3, 2), (1, 1)],  # levels of different shapes, one of a single pixel
        [(24, 77)],  # the image features of the paper's cross-attention
        [(4, 3, 2)],
        [(6, 5, 4), (3, 2, 2), (1, 1, 1)],
        [(2, 1, 7)],
    ],
)
@pytest.mark.parametrize("N, Lq, M, P, D", [(1, 7, 1, 1, 1), (2, 13, 3, 4, 5), (3, 40, 2, 8, 16)])
def test_fast_matches_reference(shapes, N, Lq, M, P, D):
    value, spatial_shapes, locations, weights = random_inputs(shapes, N, Lq, M, P, D)
    assert_matches_reference(len(shapes[0]), value, spatial_shapes, locations, weights)


@pytest.mark.parametrize("dims", [2, 3])
def test_fast_matches_reference_on_edges_and_cell_centres(dims):
    # Every point on a map edge (0 or 1) or at a cell centre, along every axis.
    shapes = [(4, 5), (2, 3)] if dims == 2 else [(4, 5, 3), (2, 3, 2)]
    value, spatial_shapes, locations, weights = random_inputs(shapes, N=2, Lq=40, M=2, P=4, D=3)
    g = torch.Generator().manual_seed(2)
    for level, shape in enumerate(shapes):
        sizes = torch.tensor(shape if dims == 3 else shape[::-1], dtype=torch.float32)  # cells along x, y(, z)
        cell = torch.randint(0, 100, locations[:, :, :, level].shape, generator=g) % sizes.long()
        centres = (cell + 0.5) / sizes
        edges = torch.randint(0, 2, centres.shape, generator=g).float()
        on_edge = torch.rand(centres.shape, generator=g) < 0.5
        locations[:, :, :, level] = torch.where(on_edge, edges, centres)
    # Values are continuous there; the gradient w.r.t. the locations takes one side of the
    # kink at a cell centre, which rounding may pick differently: compare it on the edges only.
    fast = FAST[dims](value, spatial_shapes, locations, weights)
    torch.testing.assert_close(fast, REFERENCE[dims](value, spatial_shapes, locations, weights), rtol=1e-5, atol=1e-6)
    edges_only = torch.where(torch.rand(locations.shape, generator=g) < 0.5, 0.0, 1.0)
    assert_matches_reference(dims, value, spatial_shapes, edges_only, weights)


@pytest.mark.parametrize("dims", [2, 3])
def test_fast_far_outside_is_zero_with_zero_gradients(dims):
    shapes = [(3, 4), (5, 2)] if dims == 2 else [(4, 3, 2), (2, 2, 3)]
    value, spatial_shapes, locations, weights = random_inputs(shapes)
    grad = torch.ones(value.shape[0], locations.shape[1], value.shape[2] * value.shape[3])
    for far in (-0.6, 1.6, 1e4, -1e30, 1e30):
        out, d_value, d_locations, d_weights = output_and_gradients(
            FAST[dims], value, spatial_shapes, torch.full_like(locations, far), weights, grad
        )
        assert out.abs().max() == 0 and d_value.abs().max() == 0
        assert d_locations.abs().max() == 0 and d_weights.abs().max() == 0
    # One axis outside, the others inside, and a mix compared with the reference.
    locations[..., -1] = 1.7
    assert FAST[dims](value, spatial_shapes, locations, weights).abs().max() == 0
    locations[..., -1] = torch.where(torch.rand(locations.shape[:-1]) < 0.5, 1e4, 0.5)
    assert_matches_reference(dims, value, spatial_shapes, locations, weights)


def test_fast_non_contiguous_inputs():
    # Expanded weights and transposed values, as callers may pass them.
    value, spatial_shapes, locations, weights = random_inputs([(3, 2, 4), (2, 2, 2)], N=2, M=3, D=2)
    value = value.transpose(2, 3).contiguous().transpose(2, 3)
    weights = weights[:, :1].expand_as(weights)
    assert not value.is_contiguous() and not weights.is_contiguous()
    assert_matches_reference(3, value, spatial_shapes, locations, weights)


# ----------------------------------------------------------------------------------------
# Hand-computed values


def test_2d_centre_of_a_2x2_map_is_the_mean():
    value = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 4, 1, 1)  # [[1, 2], [3, 4]] row-major
    one = torch.ones(1, 1, 1, 1, 1)

    def at(x, y):
        loc = torch.tensor([x, y]).view(1, 1, 1, 1, 1, 2)
        return core.deformable_attention_core(value, torch.tensor([[2, 2]]), loc, one).item()

    assert at(0.5, 0.5) == pytest.approx(2.5)
    assert at(0.75, 0.25) == pytest.approx(2.0)  # centre of pixel (col 1, row 0)
    assert at(0.5, 0.25) == pytest.approx(1.5)  # halfway between pixels 1 and 2
    assert at(0.0, 0.25) == pytest.approx(0.5)  # on the left edge: half of pixel (0, 0), half zero
    assert at(1.25, 0.5) == 0.0 and at(0.5, -0.25) == 0.0  # a pixel beyond the edge: zero


def test_3d_centre_of_a_2x2x2_volume_is_the_mean():
    value = torch.arange(8.0).view(1, 8, 1, 1)  # voxel (i, j, k) holds 4i + 2j + k
    one = torch.ones(1, 1, 1, 1, 1)

    def at(x, y, z):
        loc = torch.tensor([x, y, z]).view(1, 1, 1, 1, 1, 3)
        return core.deformable_attention_core_3d(value, torch.tensor([[2, 2, 2]]), loc, one).item()

    assert at(0.5, 0.5, 0.5) == pytest.approx(3.5)
    assert at(0.75, 0.25, 0.75) == pytest.approx(5.0)  # centre of voxel (1, 0, 1)
    assert at(0.75, 0.25, 0.5) == pytest.approx(4.5)  # halfway between voxels (1, 0, 0) and (1, 0, 1)
    assert at(0.75, 0.25, 1.0) == pytest.approx(2.5)  # on the top face: half of voxel (1, 0, 1)


def test_heads_weights_and_levels_by_hand():
    # Two heads (head 1 is 10x head 0), two levels (a 1 x 1 map of 5 and the 2 x 2 map), two points.
    maps = torch.tensor([5.0, 1.0, 2.0, 3.0, 4.0])  # level 0: [5]; level 1: [[1, 2], [3, 4]]
    value = torch.stack([maps, 10 * maps], 1).view(1, 5, 2, 1)  # (N, S, M, D)
    loc = torch.tensor([[0.5, 0.5], [0.25, 0.25], [0.75, 0.75], [0.5, 0.5]])  # level 0: p0, p1; level 1: p0, p1
    loc = loc.view(1, 1, 1, 2, 2, 2).expand(1, 1, 2, 2, 2, 2)
    w = torch.tensor([0.1, 0.2, 0.3, 0.4]).view(1, 1, 1, 2, 2).expand(1, 1, 2, 2, 2)
    out = core.deformable_attention_core(value, torch.tensor([[1, 1], [2, 2]]), loc, w)
    # Level 0: point (0.25, 0.25) of a 1 x 1 map is a quarter pixel in along both axes: 5 · 0.75².
    expected = 0.1 * 5 + 0.2 * 5 * 0.75**2 + 0.3 * 4 + 0.4 * 2.5
    torch.testing.assert_close(out, torch.tensor([[[expected, 10 * expected]]]))


# ----------------------------------------------------------------------------------------
# Gradients and determinism


@pytest.mark.parametrize("dims", [2, 3])
def test_fast_gradcheck(dims):
    shapes = [(3, 4), (2, 3)] if dims == 2 else [(3, 2, 4), (2, 3, 2)]
    value, spatial_shapes, locations, weights = random_inputs(
        shapes, N=2, Lq=2, M=2, P=2, D=2, low=-0.1, high=1.1, dtype=torch.float64, seed=3
    )
    inputs = tuple(t.requires_grad_() for t in (value, locations, weights))
    assert torch.autograd.gradcheck(lambda v, loc, w: FAST[dims](v, spatial_shapes, loc, w), inputs)


@pytest.mark.parametrize("dims", [2, 3])
def test_fast_float64_matches_reference_exactly(dims):
    shapes = [(5, 7), (3, 2)] if dims == 2 else [(6, 5, 4), (3, 2, 2)]
    value, spatial_shapes, locations, weights = random_inputs(shapes, N=2, Lq=30, M=2, P=4, D=3, dtype=torch.float64)
    assert_matches_reference(dims, value, spatial_shapes, locations, weights, atol=1e-12)


@pytest.mark.parametrize("dims", [2, 3])
def test_fast_is_deterministic(dims):
    # Many points per cell and more points than one chunk: the sums run in a fixed order.
    shapes = [(6, 5)] if dims == 2 else [(4, 5, 3)]
    value, spatial_shapes, locations, weights = random_inputs(shapes, N=1, Lq=5000, M=2, P=8, D=8)
    grad = torch.randn(1, 5000, 16, generator=torch.Generator().manual_seed(5))
    first = output_and_gradients(FAST[dims], value, spatial_shapes, locations, weights, grad)
    second = output_and_gradients(FAST[dims], value, spatial_shapes, locations, weights, grad)
    assert all(torch.equal(a, b) for a, b in zip(first, second))


def test_fast_without_queries_and_without_gradients():
    value, spatial_shapes, locations, weights = random_inputs([(3, 4)], N=2, Lq=0, M=2, D=3)
    assert core.deformable_attention_core(value, spatial_shapes, locations, weights).shape == (2, 0, 6)
    value, spatial_shapes, locations, weights = random_inputs([(3, 4, 2)])
    with torch.no_grad():
        out = core.deformable_attention_core_3d(value, spatial_shapes, locations, weights)
    torch.testing.assert_close(out, core.deformable_attention_core_3d_reference(value, spatial_shapes, locations, weights))


# ----------------------------------------------------------------------------------------
# Bad inputs


@pytest.mark.parametrize("dims", [2, 3])
@pytest.mark.parametrize(
    "bad, message",
    [
        ("value", "value must be"),
        ("value rows", "value has S="),
        ("float shapes", "spatial_shapes must be an integer tensor"),
        ("weights", "attention_weights must be"),
        ("locations", "sampling_locations must be"),
    ],
)
def test_fast_rejects_bad_inputs(dims, bad, message):
    shapes = [(3, 4), (5, 2)] if dims == 2 else [(3, 4, 2), (2, 2, 2)]
    value, spatial_shapes, locations, weights = random_inputs(shapes)
    N, S, M, D = value.shape
    if bad == "value":
        value = value[0]  # (S, M, D)
    elif bad == "value rows":
        value = torch.zeros(N, S + 1, M, D)
    elif bad == "float shapes":
        spatial_shapes = spatial_shapes.float()
    elif bad == "weights":
        weights = weights[..., :-1]  # P does not match
    else:
        locations = torch.zeros(*locations.shape[:-1], 5 - dims)  # the other op's (x, y(, z))
    with pytest.raises(ValueError, match=message):
        FAST[dims](value, spatial_shapes, locations, weights)


def test_the_chosen_kernel_runs(kernel):
    value, spatial_shapes, locations, weights = random_inputs([(3, 4, 2)])
    out = core.deformable_attention_core_3d(value.requires_grad_(), spatial_shapes, locations, weights)
    assert core.kernel() == kernel
    assert out.grad_fn.name() == ("_CompiledCoreBackward" if kernel == "compiled" else "_DeformableAttentionCoreBackward")


def test_an_unknown_kernel_is_named(monkeypatch):
    monkeypatch.setenv("VOXFORMER_EDU_KERNEL", "cuda")
    with pytest.raises(ValueError, match=r"VOXFORMER_EDU_KERNEL='cuda': expected one of \('torch', 'compiled'\)"):
        core.deformable_attention_core(*random_inputs([(3, 4)]))


def test_a_kernel_that_cannot_be_built_falls_back_with_a_warning(monkeypatch):
    from torch.utils import cpp_extension

    def no_compiler(*args, **kwargs):
        raise RuntimeError("Ninja is required to load C++ extensions")

    monkeypatch.setattr(cpp_extension, "load", no_compiler)
    monkeypatch.setattr(core, "_BUILT", {})
    monkeypatch.setenv("VOXFORMER_EDU_KERNEL", "compiled")
    inputs = random_inputs([(3, 4)])
    with pytest.warns(UserWarning, match="could not be built .*Ninja is required.*using the PyTorch path"):
        out = core.deformable_attention_core(*inputs)
    torch.testing.assert_close(out, core.deformable_attention_core_reference(*inputs))
