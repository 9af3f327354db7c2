"""Stage-1 occupancy network Θ_occ (§3.3): shapes, size, layout, a tiny overfit."""

import math

import pytest
import torch

from voxformer_edu.losses import occupancy_bce_loss
from voxformer_edu.occupancy import OccupancyConfig, OccupancyNet, predict_occupancy

torch.set_num_threads(1)


def small_config(**overrides):
    """The tiny network on a 64 x 64 x 32 input (a quarter of the real grid sideways)."""
    fields = dict(input_shape=(64, 64, 32), output_shape=(32, 32, 16))
    fields.update(overrides)
    return OccupancyConfig(**{**OccupancyConfig.tiny().__dict__, **fields})


def n_params(model):
    return sum(p.numel() for p in model.parameters())


def test_paper_parameter_count_is_about_0_3_m():
    n = n_params(OccupancyNet(OccupancyConfig.paper()))
    assert abs(n - 0.3e6) <= 0.1 * 0.3e6, n
    assert n_params(OccupancyNet(OccupancyConfig.tiny())) < n / 5


def test_presets_keep_the_grids():
    for config in (OccupancyConfig.paper(), OccupancyConfig.tiny()):
        assert config.input_shape == (256, 256, 32) and config.output_shape == (128, 128, 16)
    assert OccupancyConfig.paper().encoder_channels == (32, 48, 64, 80)


@pytest.mark.parametrize("preset", ["paper", "tiny"])
def test_full_size_forward_shape(preset):
    model = OccupancyNet(getattr(OccupancyConfig, preset)()).eval()
    m_in = torch.rand(1, 256, 256, 32) < 0.05
    with torch.no_grad():
        logits = model(m_in)
    assert logits.shape == (1, 2, 128, 128, 16) and logits.dtype == torch.float32
    assert torch.isfinite(logits).all()
    assert predict_occupancy(logits).shape == (1, 128, 128, 16)


@pytest.mark.parametrize("B", [1, 3])
@pytest.mark.parametrize("grid", [((64, 64, 32), (32, 32, 16)), ((32, 48, 8), (16, 24, 4))])
def test_shapes_for_other_grids_and_batches(B, grid):
    config = small_config(input_shape=grid[0], output_shape=grid[1], head_features=2)
    model = OccupancyNet(config).eval()
    m_in = (torch.rand(B, *grid[0]) < 0.1).float()
    with torch.no_grad():
        assert model(m_in).shape == (B, 2, *grid[1])


def test_samples_of_a_batch_are_independent_in_eval_mode():
    model = OccupancyNet(small_config()).eval()
    m_in = torch.rand(3, 64, 64, 32) < 0.1
    with torch.no_grad():
        batched = model(m_in)
        single = model(m_in[1:2])
    torch.testing.assert_close(batched[1:2], single, rtol=1e-5, atol=1e-5)


def test_eval_forward_is_deterministic_and_input_dtypes_agree():
    model = OccupancyNet(small_config()).eval()
    m_in = torch.rand(2, 64, 64, 32) < 0.1
    with torch.no_grad():
        a = model(m_in)
        b = model(m_in)
        c = model(m_in.to(torch.uint8))
    assert torch.equal(a, b) and torch.equal(a, c)


def test_x_y_are_the_image_axes():
    # Freshly initialised (zero biases, identity batch norm) an empty grid gives logits 0
    # and one point gives a response around it. Convolutions commute with shifts, so moving
    # the point by (8, 16) voxels in (x, y) moves the response by (4, 8) on the 1:2 grid:
    # x and y are the image axes, in that order, and the 1:2 grid keeps them.
    config = small_config(input_shape=(160, 160, 32), output_shape=(80, 80, 16), head_dilations=(1,))
    model = OccupancyNet(config).eval()
    a = torch.zeros(1, 160, 160, 32)
    b = torch.zeros(1, 160, 160, 32)
    a[0, 72, 70, 5] = 1
    b[0, 80, 86, 5] = 1
    with torch.no_grad():
        assert (model(torch.zeros_like(a)) == 0).all()
        ra, rb = model(a), model(b)
    assert ra.abs().sum() > 0
    torch.testing.assert_close(rb[..., 4:, 8:, :], ra[..., :-4, :-8, :])
    # the point's height matters: the same column at another height gives another response
    c = torch.zeros(1, 160, 160, 32)
    c[0, 72, 70, 25] = 1
    with torch.no_grad():
        assert not torch.allclose(model(c), ra)


def test_predict_occupancy_is_argmax():
    logits = torch.tensor([[0.0, 1.0], [2.0, -1.0], [0.5, 0.5]]).T.reshape(1, 2, 3, 1, 1)
    assert predict_occupancy(logits).reshape(-1).tolist() == [True, False, False]
    with pytest.raises(ValueError, match=r"\(B, 2, X, Y, Z\)"):
        predict_occupancy(torch.zeros(1, 3, 2, 2, 2))


def test_bad_input_shapes():
    model = OccupancyNet(small_config())
    with pytest.raises(ValueError, match=r"expected \(B, 64, 64, 32\)"):
        model(torch.zeros(1, 64, 64, 16))
    with pytest.raises(ValueError, match="m_in has shape"):
        model(torch.zeros(64, 64, 32))
    with pytest.raises(ValueError, match="divisible by 8"):
        OccupancyNet(small_config(input_shape=(60, 64, 32), output_shape=(30, 32, 16)))
    with pytest.raises(ValueError, match="half the input"):
        OccupancyNet(small_config(output_shape=(64, 64, 16)))


def test_tiny_overfit_lowers_the_bce():
    # One random M_in on a 32 x 32 x 32 grid; a 1:2 voxel is occupied (class 9, say) when its
    # 2x2x2 block holds a point. 80 steps must beat, by far, the best constant prediction.
    torch.manual_seed(0)
    model = OccupancyNet(small_config(input_shape=(32, 32, 32), output_shape=(16, 16, 16)))
    g = torch.Generator().manual_seed(1)
    m_in = torch.rand(1, 32, 32, 32, generator=g) < 0.03
    occupied = torch.nn.functional.max_pool3d(m_in.float()[:, None], 2)[:, 0] > 0  # (1, 16, 16, 16)
    target = torch.where(occupied, 9, 0)
    target[torch.rand(target.shape, generator=g) < 0.1] = 255
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    losses = []
    for _ in range(80):
        opt.zero_grad()
        loss = occupancy_bce_loss(model(m_in), target)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    q = (target[target != 255] != 0).float().mean().item()
    prior_entropy = -(q * math.log(q) + (1 - q) * math.log(1 - q))  # BCE of always predicting q
    assert losses[-1] < 0.3 * losses[0] and losses[-1] < 0.5 * prior_entropy, losses[::10]
    model.eval()
    with torch.no_grad():
        pred = predict_occupancy(model(m_in))
    keep = target != 255
    accuracy = (pred[keep] == (target[keep] != 0)).float().mean().item()
    assert accuracy > max(q, 1 - q) + 0.05
