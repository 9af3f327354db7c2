"""Eq. 3, the deformable attention core (attention_core), in each of its three implementations
(`core`: "reference", "fast", "compiled"): against a float64 loop written from the paper's
equation (outputs and the gradients w.r.t. all three tensor inputs), hand-computed values and
gradcheck; "fast" and "compiled" also against the reference in float32 at the model's sizes;
determinism, the dispatch and bad inputs. Every test runs once per core; where the compiled
kernel cannot be built, its runs are skipped with the reason."""

import itertools
import math

import pytest
import torch

from voxformer_edu.attention_core import (CORES, deformable_attention_core, deformable_attention_core_3d,
                                          deformable_attention_core_reference)
from voxformer_edu.ops import compiled

torch.set_num_threads(1)

OPS = {2: deformable_attention_core, 3: deformable_attention_core_3d}


def _skip_unbuildable(core):
    if core == "compiled" and compiled.compiled_kernel() is None:
        pytest.skip("the compiled core cannot be built here (a C++ compiler and ninja are needed)")


@pytest.fixture(params=CORES)
def core(request):
    """Each test once per implementation of Eq. 3."""
    _skip_unbuildable(request.param)
    return request.param


@pytest.fixture(params=[c for c in CORES if c != "reference"])
def fast_core(request):
    """The implementations that are checked against the reference."""
    _skip_unbuildable(request.param)
    return request.param


# ----------------------------------------------------------------------------------------
# Eq. 3 by a loop, in float64


def naive_core(value, shapes, locations, weights):
    """Eq. 3 one sample and one corner at a time, from the paper and align_corners=False alone:
    a location x on a map of n cells sits at x·n - 0.5 in cell units (cell i centred at i);
    each of the 2^dims cells around it weighs Π_a (1 - |c_a - cell_a|) and reads 0 off the map;
    out[n, q, head m] = Σ_l Σ_p A · F_lm(location). Differentiable by autograd."""
    N, S, M, D = value.shape
    _, Lq, _, L, P, dims = locations.shape
    starts = [0]
    for size in shapes:
        starts.append(starts[-1] + math.prod(size))
    rows = []
    for n in range(N):
        for q in range(Lq):
            heads = []
            for m in range(M):
                total = value.new_zeros(D)
                for level, size in enumerate(shapes):
                    along = (size[1], size[0]) if dims == 2 else tuple(size)  # cells along x, y(, z)
                    for p in range(P):
                        c = [locations[n, q, m, level, p, a] * along[a] - 0.5 for a in range(dims)]
                        low = [math.floor(ca.item()) for ca in c]
                        for corner in itertools.product((0, 1), repeat=dims):
                            cell = [lo + bit for lo, bit in zip(low, corner)]
                            if not all(0 <= ca < na for ca, na in zip(cell, along)):
                                continue  # zero padding
                            w = math.prod(1 - (ca - cell_a).abs() for ca, cell_a in zip(c, cell))
                            if dims == 2:
                                row = cell[1] * size[1] + cell[0]  # (col, row) of a row-major (H, W) map
                            else:
                                row = (cell[0] * size[1] + cell[1]) * size[2] + cell[2]  # x-major (X, Y, Z)
                            total = total + weights[n, q, m, level, p] * w * value[n, starts[level] + row, m]
                heads.append(total)
            rows.append(torch.cat(heads))
    return torch.stack(rows).view(N, Lq, M * D) if rows else value.new_zeros(N, Lq, M * D)


def random_inputs(shapes, N=2, Lq=6, M=2, P=3, D=4, low=-0.3, high=1.3, dtype=torch.float32, seed=0):
    """value (N, S, M, D), spatial_shapes (L, dims), locations (N, Lq, M, L, P, dims) uniform in
    [low, high] (so partly outside the maps), weights (N, Lq, M, L, P) in [0, 1].

    In float32 the locations are multiples of 2^-12: the reference and the fast cores turn a
    location into a cell coordinate by different float operations (location · n - 0.5 against
    grid_sample's unnormalisation of 2 · location - 1), which agree bit for bit only there.
    Elsewhere they differ in the last bit, and the gradient w.r.t. a location amplifies that
    by the map size squared (~1e-3 on a 24 x 77 map); the float64 tests take any location.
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
    """op's output and its gradients w.r.t. value, locations and weights for the output gradient
    `grad` (zeros where an input does not reach the output)."""
    inputs = [t.detach().clone().requires_grad_() for t in (value, locations, weights)]
    out = op(inputs[0], spatial_shapes, inputs[1], inputs[2])
    grads = torch.autograd.grad(out, inputs, grad, allow_unused=True) if out.requires_grad else (None,) * 3
    return (out, *(torch.zeros_like(t) if g is None else g for t, g in zip(inputs, grads)))


def assert_close_per_cell(actual, expected, spatial_shapes, rtol, atol):
    """Outputs and gradients equal; the gradient w.r.t. the locations compared per cell
    (divided by the cells per unit of location along each axis): it is a difference of
    nearly equal corner terms times the map size, so float32 rounding in it grows with the map."""
    dims = spatial_shapes.shape[1]
    cells = (spatial_shapes.flip(-1) if dims == 2 else spatial_shapes).to(actual[0].dtype)  # (L, dims) along x, y(, z)
    per_cell = (1, 1, cells[:, None, :], 1)  # (L, 1, dims) broadcasts over (N, Lq, M, L, P, dims)
    for name, a, e, scale in zip(("output", "d value", "d locations", "d weights"), actual, expected, per_cell):
        torch.testing.assert_close(a / scale, e / scale, rtol=rtol, atol=atol, msg=lambda m: f"{name}: {m}")


def output_gradient(value, locations, seed=1):
    N, M, D = value.shape[0], value.shape[2], value.shape[3]
    return torch.randn(N, locations.shape[1], M * D, generator=torch.Generator().manual_seed(seed), dtype=value.dtype)


def assert_matches_naive(core, value, spatial_shapes, locations, weights):
    """`core`'s output and gradients equal the float64 loop's to 1e-10 (relative) and 1e-12."""
    dims = spatial_shapes.shape[1]
    grad = output_gradient(value, locations)
    actual = output_and_gradients(lambda *a: OPS[dims](*a, core=core), value, spatial_shapes, locations, weights, grad)
    naive = output_and_gradients(lambda v, s, loc, w: naive_core(v, s.tolist(), loc, w),
                                 value, spatial_shapes, locations, weights, grad)
    assert_close_per_cell(actual, naive, spatial_shapes, rtol=1e-10, atol=1e-12)


def assert_matches_reference(core, value, spatial_shapes, locations, weights, atol=1e-5):
    """`core`'s output and gradients equal the reference's to rtol 1e-5 (and atol)."""
    dims = spatial_shapes.shape[1]
    grad = output_gradient(value, locations)
    actual = output_and_gradients(lambda *a: OPS[dims](*a, core=core), value, spatial_shapes, locations, weights, grad)
    reference = output_and_gradients(deformable_attention_core_reference, value, spatial_shapes, locations, weights, grad)
    assert_close_per_cell(actual, reference, spatial_shapes, rtol=1e-5, atol=atol)


# ----------------------------------------------------------------------------------------
# Every core against the loop, float64


@pytest.mark.parametrize(
    "shapes",
    [
        [(3, 4)],
        [(1, 6), (4, 4), (2, 3)],  # levels of different shapes
        [(4, 3, 2)],
        [(2, 5, 3), (3, 2, 4), (1, 1, 1)],  # one volume of a single voxel
    ],
)
@pytest.mark.parametrize("N, Lq, M, P, D", [(1, 1, 1, 1, 1), (2, 5, 2, 3, 3)])
def test_matches_the_loop_of_eq3(core, shapes, N, Lq, M, P, D):
    value, spatial_shapes, locations, weights = random_inputs(shapes, N, Lq, M, P, D, dtype=torch.float64)
    assert_matches_naive(core, value, spatial_shapes, locations, weights)


def test_non_contiguous_inputs(core):
    # Expanded weights and transposed values, as callers may pass them.
    value, spatial_shapes, locations, weights = random_inputs([(3, 2, 4), (2, 2, 2)], N=2, M=3, D=2, dtype=torch.float64)
    value = value.transpose(2, 3).contiguous().transpose(2, 3)
    weights = weights[:, :1].expand_as(weights)
    assert not value.is_contiguous() and not weights.is_contiguous()
    assert_matches_naive(core, value, spatial_shapes, locations, weights)


@pytest.mark.parametrize("dims", [2, 3])
def test_gradcheck(core, dims):
    shapes = [(3, 4), (2, 3)] if dims == 2 else [(3, 2, 4), (2, 3, 2)]
    value, spatial_shapes, locations, weights = random_inputs(
        shapes, N=2, Lq=2, M=2, P=2, D=2, low=-0.1, high=1.1, dtype=torch.float64, seed=3
    )
    inputs = tuple(t.requires_grad_() for t in (value, locations, weights))
    assert torch.autograd.gradcheck(lambda v, loc, w: OPS[dims](v, spatial_shapes, loc, w, core=core), inputs)


# ----------------------------------------------------------------------------------------
# Hand-computed values


def test_2d_by_hand(core):
    value = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 4, 1, 1)  # one 2 x 2 map [[1, 2], [3, 4]], row-major
    one = torch.ones(1, 1, 1, 1, 1)

    def at(x, y):
        loc = torch.tensor([x, y]).view(1, 1, 1, 1, 1, 2)
        return deformable_attention_core(value, torch.tensor([[2, 2]]), loc, one, core=core).item()

    assert at(0.5, 0.5) == pytest.approx(2.5)  # the centre of the map: the mean of the 4 pixels
    assert at(0.75, 0.25) == pytest.approx(2.0)  # centre of pixel (col 1, row 0)
    assert at(0.25, 0.75) == pytest.approx(3.0)  # centre of pixel (col 0, row 1)
    assert at(0.5, 0.25) == pytest.approx(1.5)  # halfway between pixels 1 and 2
    assert at(0.0, 0.25) == pytest.approx(0.5)  # on the left edge: half of pixel (0, 0), half zero
    assert at(0.25, 1.0) == pytest.approx(1.5)  # on the bottom edge: half of pixel (0, 1)
    assert at(1.25, 0.5) == 0.0 and at(0.5, -0.25) == 0.0  # a pixel beyond the edge: zero


def test_3d_by_hand(core):
    value = torch.arange(8.0).view(1, 8, 1, 1)  # a 2 x 2 x 2 volume, voxel (i, j, k) holds 4i + 2j + k
    one = torch.ones(1, 1, 1, 1, 1)

    def at(x, y, z):
        loc = torch.tensor([x, y, z]).view(1, 1, 1, 1, 1, 3)
        return deformable_attention_core_3d(value, torch.tensor([[2, 2, 2]]), loc, one, core=core).item()

    assert at(0.5, 0.5, 0.5) == pytest.approx(3.5)
    assert at(0.75, 0.25, 0.75) == pytest.approx(5.0)  # centre of voxel (1, 0, 1)
    assert at(0.75, 0.25, 0.5) == pytest.approx(4.5)  # halfway between voxels (1, 0, 0) and (1, 0, 1)
    assert at(0.75, 0.25, 1.0) == pytest.approx(2.5)  # on the top face: half of voxel (1, 0, 1)


def test_3d_axis_order(core):
    X, Y, Z = 5, 3, 4
    volume = torch.zeros(X, Y, Z)
    volume[2, 0, 1] = 7.0
    value = volume.reshape(1, X * Y * Z, 1, 1)  # x-major: index 2·12 + 0·4 + 1 = 25
    assert value[0, 25, 0, 0] == 7.0

    def at(x, y, z):
        loc = torch.tensor([x, y, z]).view(1, 1, 1, 1, 1, 3)
        return deformable_attention_core_3d(value, torch.tensor([[X, Y, Z]]), loc, torch.ones(1, 1, 1, 1, 1),
                                            core=core).item()

    assert at(2.5 / X, 0.5 / Y, 1.5 / Z) == pytest.approx(7.0)  # the centre of voxel (2, 0, 1)
    assert at(1.5 / X, 0.5 / Y, 2.5 / Z) == 0.0  # the transposed voxel (z, y, x) is inside the grid and empty
    assert at(2.5 / X, 0.5 / Y, 2.0 / Z) == pytest.approx(3.5)  # half a voxel towards +z: half the value


def test_heads_weights_and_levels_by_hand(core):
    # Two heads (head 1 is 10x head 0), two levels (a 1 x 1 map of 5 and the 2 x 2 map), two points.
    maps = torch.tensor([5.0, 1.0, 2.0, 3.0, 4.0])  # level 0: [5]; level 1: [[1, 2], [3, 4]]
    value = torch.stack([maps, 10 * maps], 1).view(1, 5, 2, 1)  # (N, S, M, D)
    loc = torch.tensor([[0.5, 0.5], [0.25, 0.25], [0.75, 0.75], [0.5, 0.5]])  # level 0: p0, p1; level 1: p0, p1
    loc = loc.view(1, 1, 1, 2, 2, 2).expand(1, 1, 2, 2, 2, 2)
    w = torch.tensor([0.1, 0.2, 0.3, 0.4]).view(1, 1, 1, 2, 2).expand(1, 1, 2, 2, 2)
    out = deformable_attention_core(value, torch.tensor([[1, 1], [2, 2]]), loc, w, core=core)
    # Level 0: point (0.25, 0.25) of a 1 x 1 map is a quarter pixel in along both axes: 5 · 0.75².
    expected = 0.1 * 5 + 0.2 * 5 * 0.75**2 + 0.3 * 4 + 0.4 * 2.5
    torch.testing.assert_close(out, torch.tensor([[[expected, 10 * expected]]]))


@pytest.mark.parametrize("dims", [2, 3])
def test_far_outside_is_zero_with_zero_gradients(core, dims):
    shapes = [(3, 4), (5, 2)] if dims == 2 else [(4, 3, 2), (2, 2, 3)]
    value, spatial_shapes, locations, weights = random_inputs(shapes)
    grad = torch.ones(value.shape[0], locations.shape[1], value.shape[2] * value.shape[3])
    op = lambda *a: OPS[dims](*a, core=core)  # noqa: E731
    for far in (-0.6, 1.6, 1e4):
        out, d_value, d_locations, d_weights = output_and_gradients(
            op, value, spatial_shapes, torch.full_like(locations, far), weights, grad
        )
        assert out.abs().max() == 0 and d_value.abs().max() == 0
        assert d_locations.abs().max() == 0 and d_weights.abs().max() == 0
    locations[..., -1] = 1.7  # one axis outside, the others inside
    assert op(value, spatial_shapes, locations, weights).abs().max() == 0


@pytest.mark.parametrize("dims", [2, 3])
def test_fast_cores_take_any_far_location(fast_core, dims):
    # Beyond what grid_sample's index arithmetic holds: still zero, with zero gradients.
    shapes = [(3, 4)] if dims == 2 else [(4, 3, 2)]
    value, spatial_shapes, locations, weights = random_inputs(shapes)
    grad = torch.ones(value.shape[0], locations.shape[1], value.shape[2] * value.shape[3])
    for far in (-1e30, 1e30):
        results = output_and_gradients(lambda *a: OPS[dims](*a, core=fast_core), value, spatial_shapes,
                                       torch.full_like(locations, far), weights, grad)
        assert all(t.abs().max() == 0 for t in results)


# ----------------------------------------------------------------------------------------
# The fast cores against the reference, float32, at the model's sizes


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
def test_matches_reference_in_float32(fast_core, shapes, N, Lq, M, P, D):
    value, spatial_shapes, locations, weights = random_inputs(shapes, N, Lq, M, P, D)
    assert_matches_reference(fast_core, value, spatial_shapes, locations, weights)


@pytest.mark.parametrize("dims", [2, 3])
def test_matches_reference_on_edges_and_cell_centres(fast_core, dims):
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
    out = OPS[dims](value, spatial_shapes, locations, weights, core=fast_core)
    torch.testing.assert_close(out, deformable_attention_core_reference(value, spatial_shapes, locations, weights),
                               rtol=1e-5, atol=1e-6)
    edges_only = torch.where(torch.rand(locations.shape, generator=g) < 0.5, 0.0, 1.0)
    assert_matches_reference(fast_core, value, spatial_shapes, edges_only, weights)


@pytest.mark.parametrize("dims", [2, 3])
def test_matches_reference_with_points_far_off_one_axis(fast_core, dims):
    shapes = [(3, 4), (5, 2)] if dims == 2 else [(4, 3, 2), (2, 2, 3)]
    value, spatial_shapes, locations, weights = random_inputs(shapes)
    locations[..., -1] = torch.where(torch.rand(locations.shape[:-1], generator=torch.Generator().manual_seed(4)) < 0.5,
                                     1e4, 0.5)
    assert_matches_reference(fast_core, value, spatial_shapes, locations, weights)


# ----------------------------------------------------------------------------------------
# Determinism, no queries, no gradients


@pytest.mark.parametrize("dims", [2, 3])
def test_is_deterministic(core, dims):
    # Many points per cell and more points than one chunk of the fast core: the sums run in a fixed order.
    shapes = [(6, 5)] if dims == 2 else [(4, 5, 3)]
    value, spatial_shapes, locations, weights = random_inputs(shapes, N=1, Lq=5000, M=2, P=8, D=8)
    grad = torch.randn(1, 5000, 16, generator=torch.Generator().manual_seed(5))
    op = lambda *a: OPS[dims](*a, core=core)  # noqa: E731
    first = output_and_gradients(op, value, spatial_shapes, locations, weights, grad)
    second = output_and_gradients(op, value, spatial_shapes, locations, weights, grad)
    assert all(torch.equal(a, b) for a, b in zip(first, second))


def test_without_queries_and_without_gradients(core):
    value, spatial_shapes, locations, weights = random_inputs([(3, 4)], N=2, Lq=0, M=2, D=3)
    assert deformable_attention_core(value, spatial_shapes, locations, weights, core=core).shape == (2, 0, 6)
    value, spatial_shapes, locations, weights = random_inputs([(3, 4, 2)], dtype=torch.float64)
    with torch.no_grad():
        out = deformable_attention_core_3d(value, spatial_shapes, locations, weights, core=core)
    torch.testing.assert_close(out, naive_core(value, spatial_shapes.tolist(), locations, weights), rtol=1e-10, atol=1e-12)


# ----------------------------------------------------------------------------------------
# The dispatch and bad inputs


@pytest.mark.parametrize("dims", [2, 3])
def test_the_chosen_core_runs(core, dims, graph_nodes):
    shapes = [(3, 4)] if dims == 2 else [(3, 4, 2)]
    value, spatial_shapes, locations, weights = random_inputs(shapes)
    out = OPS[dims](value.requires_grad_(), spatial_shapes, locations, weights, core=core)
    expected = {"reference": f"GridSampler{dims}DBackward0", "fast": "_DeformableAttentionCoreBackward",
                "compiled": "_CompiledCoreBackward"}
    assert {name for name in expected.values() if name in graph_nodes(out)} == {expected[core]}


def test_the_default_core_is_fast():
    value, spatial_shapes, locations, weights = random_inputs([(3, 4)])
    assert deformable_attention_core(value.requires_grad_(), spatial_shapes, locations, weights).grad_fn.name() == \
        "_DeformableAttentionCoreBackward"


@pytest.mark.parametrize("dims", [2, 3])
def test_an_unknown_core_is_named(dims):
    shapes = [(3, 4)] if dims == 2 else [(3, 4, 2)]
    with pytest.raises(ValueError, match=r"core must be one of \('reference', 'fast', 'compiled'\), got 'cuda'"):
        OPS[dims](*random_inputs(shapes), core="cuda")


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
def test_bad_inputs_are_refused(core, dims, bad, message):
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
        OPS[dims](value, spatial_shapes, locations, weights, core=core)


def test_a_compiled_core_that_cannot_be_built_runs_fast_with_a_warning(monkeypatch):
    from torch.utils import cpp_extension

    def no_compiler(*args, **kwargs):
        raise RuntimeError("Ninja is required to load C++ extensions")

    monkeypatch.setattr(cpp_extension, "load", no_compiler)
    monkeypatch.setattr(compiled, "_BUILT", {})
    inputs = random_inputs([(3, 4)])
    with pytest.warns(UserWarning, match="'compiled': the kernel could not be built .*Ninja is required.*'fast' core"):
        out = deformable_attention_core(inputs[0].requires_grad_(), *inputs[1:], core="compiled")
    assert out.grad_fn.name() == "_DeformableAttentionCoreBackward"
    torch.testing.assert_close(out, deformable_attention_core_reference(*inputs))
